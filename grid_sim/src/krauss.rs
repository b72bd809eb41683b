//! SUMO's Krauss car-following model with the Euler update (dt = 1 s) and SUMO's default
//! passenger type: the kinematics every vehicle of [`crate::engine`] follows, and the free-flow
//! time of a lone vehicle the network's routes are measured with. Pure functions, no state.

pub const ACCEL: f64 = 2.6;
pub const DECEL: f64 = 4.5;
pub const SIGMA: f64 = 0.5;
pub const TAU: f64 = 1.0;
pub const VEH_LEN: f64 = 5.0;
pub const MIN_GAP: f64 = 2.5;
/// floor without a libm call (x86-64 baseline has no SSE4.1 roundsd).
#[inline(always)]
pub(crate) fn ffloor(x: f64) -> f64 {
    let i = x as i64 as f64;
    if i > x {
        i - 1.0
    } else {
        i
    }
}

/// SUMO's Euler brake gap (headway 0).
#[inline]
pub(crate) fn brake_gap(v: f64) -> f64 {
    // below 4.4 m/s one step stops it: `steps` is 0 and the gap 0 (the same value as the
    // formula's, without its conversions)
    if v < 4.4 {
        return 0.0;
    }
    brake_gap_formula(v)
}

/// [`brake_gap`] without its fast path.
#[inline(always)]
fn brake_gap_formula(v: f64) -> f64 {
    if v <= 0.0 {
        return 0.0;
    }
    let steps = ffloor(v * (1.0 / DECEL));
    steps * v - DECEL * steps * (steps + 1.0) * 0.5
}

/// SUMO's maximumSafeStopSpeed for the Euler update (dt = 1).
#[inline]
pub(crate) fn max_safe_stop(gap: f64, headway: f64) -> f64 {
    let g = gap - 1e-6;
    if g <= 0.0 {
        return 0.0;
    }
    if headway == 1.0 {
        let b = DECEL;
        // the same values without the root (and for n = 0 the division): most gaps in a queue,
        // then those of traffic closing up
        if g < 4.0 {
            // the formula's `n` is 0 here (the root is under 2.9 < 3), so `h` is 0 and the speed `g / 1`
            return g;
        }
        if (4.6..13.4).contains(&g) {
            // `n` is 1 (the root is in [3.02, 4.99), inside [3, 5)), so `h` is 4.5
            return b + (g - b) / 2.0;
        }
    }
    max_safe_stop_formula(gap, headway)
}

/// [`max_safe_stop`] without its fast paths.
#[inline(always)]
fn max_safe_stop_formula(gap: f64, headway: f64) -> f64 {
    let g = gap - 1e-6;
    if g <= 0.0 {
        return 0.0;
    }
    let b = DECEL;
    let t = headway;
    let n = ffloor(0.5 - (t + (1.0 + 4.0 * ((g * (2.0 / DECEL) - t) + t * t)).sqrt() * -0.5));
    let n = n.max(0.0);
    let h = 0.5 * n * (n - 1.0) * b + n * b * t;
    let r = (g - h) / (n + t);
    (n * b + r).max(0.0)
}

/// Krauss safe following speed (leader may brake at DECEL).
#[inline]
pub(crate) fn follow_speed(gap: f64, v_leader: f64) -> f64 {
    if gap < 0.0 {
        return 0.0;
    }
    max_safe_stop(gap + brake_gap(v_leader), TAU)
}

/// Speed that stops before a point `gap` metres ahead.
#[inline]
pub(crate) fn stop_speed(gap: f64) -> f64 {
    max_safe_stop(gap, 1.0)
}

/// SUMO's freeSpeed (Euler): highest speed that can still be reduced to `target` within `dist`.
#[inline]
pub(crate) fn free_speed(dist: f64, target: f64) -> f64 {
    let v = target;
    if dist < v {
        return target;
    }
    let b = DECEL;
    let y = (((((b + 2.0 * v) * (b + 2.0 * v) + 8.0 * b * dist).sqrt()) - b) * 0.5 - v) / b;
    let y = y.max(0.0);
    let yf = ffloor(y);
    let exact = (yf * yf + yf) * 0.5 * b + yf * v + if y > yf { v } else { 0.0 };
    (dist - exact).max(0.0) / (yf + 1.0) + yf * b + v
}

/// Free-flow time of a lone vehicle (speed factor 1, no dawdling) along a lane path given as
/// (length m, speed limit m/s) per lane, with the project clock: inserted at step 0 (front at
/// 5 m, speed 0), returns the step at which it leaves.
pub fn lone_vehicle_time(path: &[(f64, f64)]) -> f64 {
    let mut idx = 0usize;
    let mut pos = VEH_LEN;
    let mut v = 0.0f64;
    let mut t = 0u32;
    loop {
        t += 1;
        let (len, vlim) = path[idx];
        let mut vmax = vlim.min(v + ACCEL);
        if idx + 1 < path.len() {
            let next_vlim = path[idx + 1].1;
            if next_vlim < vlim {
                vmax = vmax.min(free_speed(len - pos, next_vlim));
            }
        }
        v = vmax.max((v - DECEL).max(0.0).min(vmax));
        pos += v;
        while pos > path[idx].0 {
            pos -= path[idx].0;
            idx += 1;
            if idx == path.len() {
                return t as f64;
            }
        }
        if t > 100_000 {
            return t as f64;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fast paths give the formulas' values bit for bit, on a fine sweep across their
    /// thresholds and beyond, and at the representable neighbours of the thresholds.
    #[test]
    fn fast_paths_are_the_formulas() {
        let mut xs: Vec<f64> = (0..=400_000).map(|i| i as f64 * 5e-5).collect();
        for c in [4.0 + 1e-6, 4.4, 4.5, 1e-6, 4.6 + 1e-6, 13.4 + 1e-6f64] {
            for k in 0..64u64 {
                xs.push(f64::from_bits(c.to_bits() - k));
                xs.push(f64::from_bits(c.to_bits() + k));
            }
        }
        xs.extend([-1.0, -0.0, f64::MIN_POSITIVE, 1e-300]);
        for &x in &xs {
            assert_eq!(
                brake_gap(x).to_bits(),
                brake_gap_formula(x).to_bits(),
                "brake_gap({x})"
            );
            for t in [1.0, TAU, 0.5, 2.0] {
                assert_eq!(
                    max_safe_stop(x, t).to_bits(),
                    max_safe_stop_formula(x, t).to_bits(),
                    "max_safe_stop({x}, {t})"
                );
            }
        }
    }
}
