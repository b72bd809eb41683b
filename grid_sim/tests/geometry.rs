//! The generated 3x3 reproduces the reference geometry and the 144 routes of the route file.

use grid_sim::network::{
    reference_routes_3x3, reference_signal_id, Network, SegKind, LEFT, RIGHT, STRAIGHT,
};

#[test]
fn lane_lengths_and_counts_match_reference() {
    let net = Network::build(3, 3, true);
    let mut by_kind = std::collections::HashMap::new();
    let mut edge_sum = 0.0;
    let mut internal_sum = 0.0;
    for s in &net.segs {
        *by_kind.entry(format!("{:?}", s.kind)).or_insert(0usize) += 1;
        match s.kind {
            SegKind::Internal => internal_sum += s.len,
            _ => edge_sum += s.len,
        }
        match s.kind {
            SegKind::Entry | SegKind::Exit => assert!((s.len - 200.0).abs() < 1e-9),
            SegKind::OutConnector => assert!((s.len - 89.6).abs() < 1e-9),
            SegKind::Approach => {
                assert!((s.len - 79.2).abs() < 1e-9 || (s.len - 89.6).abs() < 1e-9)
            }
            SegKind::Internal => {}
        }
    }
    // lanes: 12 entry, 12 exit, 12 + 12 connectors, 24 inner links, 2 lanes each
    assert_eq!(by_kind["Entry"], 24);
    assert_eq!(by_kind["Exit"], 24);
    assert_eq!(by_kind["OutConnector"], 24);
    assert_eq!(by_kind["Approach"], 2 * (12 + 24));
    assert_eq!(by_kind["Internal"], 9 * 12);
    assert_eq!(net.entrances.len(), 12);
    // spec check value: edges 17,702.4 m + signal internal lanes 9 x 196.72 m + boundary 12 x 0.4 m
    assert!(
        (edge_sum - 17_702.4).abs() < 1e-6,
        "edge lane sum {}",
        edge_sum
    );
    assert!(
        (internal_sum - 9.0 * 196.72).abs() < 1e-6,
        "internal sum {}",
        internal_sum
    );
    let total = edge_sum + internal_sum + 12.0 * 0.4;
    assert!((total - 19_477.68).abs() < 1e-6, "total {}", total);
    // 8 bidder lanes per signal, 72 in all, each approach lane exactly once
    let mut seen = std::collections::HashSet::new();
    for b in &net.bidders {
        for &l in b {
            assert!(seen.insert(l));
        }
    }
    assert_eq!(seen.len(), 72);
}

#[test]
fn reference_routes_walk_and_lengths() {
    let net = Network::build(3, 3, true);
    let refs = reference_routes_3x3();
    assert_eq!(refs.len(), 144);
    assert_eq!(net.routes.len(), 144);
    let mut per_n = [0usize; 6];
    let (mut s, mut r, mut l) = (0, 0, 0);
    for (i, rr) in refs.iter().enumerate() {
        let (exit, sigs) = net.walk(rr.entrance, &rr.turns).expect("valid route");
        assert_eq!(exit, rr.exit, "route {}", rr.route_id);
        assert_eq!(sigs.len(), rr.n_signals);
        for (k, &sg) in sigs.iter().enumerate() {
            let (row, col) = net.sig_rc(sg);
            assert_eq!(
                reference_signal_id(row, col),
                rr.signals[k],
                "route {} signal {}",
                rr.route_id,
                k
            );
        }
        let ro = &net.routes[i];
        assert!(
            (ro.edge_length_m - rr.sum_edge_length_m).abs() < 1e-6,
            "route {}: {} vs {}",
            rr.route_id,
            ro.edge_length_m,
            rr.sum_edge_length_m
        );
        per_n[rr.n_signals] += 1;
        for &t in &rr.turns {
            match t {
                STRAIGHT => s += 1,
                RIGHT => r += 1,
                LEFT => l += 1,
                _ => unreachable!(),
            }
        }
    }
    assert_eq!(&per_n[1..], &[8, 32, 44, 32, 28]);
    assert_eq!((s, r, l), (256, 120, 96));
    let mean_signals = refs.iter().map(|r| r.n_signals as f64).sum::<f64>() / 144.0;
    assert!((mean_signals - 3.28).abs() < 0.01);
}

#[test]
fn generated_shortest_paths_match_reference_lengths() {
    let net = Network::build(3, 3, false);
    let refs = reference_routes_3x3();
    assert_eq!(net.routes.len(), 144);
    let mut identical = 0;
    for (i, ro) in net.routes.iter().enumerate() {
        let rr = refs
            .iter()
            .find(|r| r.entrance == ro.entrance as usize && r.exit == ro.exit as usize)
            .unwrap();
        assert_eq!(
            ro.n as usize, rr.n_signals,
            "OD {}->{}",
            ro.entrance, ro.exit
        );
        assert!((ro.edge_length_m - rr.sum_edge_length_m).abs() < 1e-6);
        if net.route_turns(i as u32) == rr.turns.as_slice() {
            identical += 1;
        }
    }
    // ties are resolved differently from the reference; most routes still coincide
    eprintln!(
        "{} of 144 generated routes identical to the reference file",
        identical
    );
    assert!(identical >= 72, "only {} identical routes", identical);
}

#[test]
fn free_flow_times_close_to_reference_min_times() {
    // The reference minimum time is a lone SUMO vehicle's duration + 1 s, with dawdling; ours is a
    // lone vehicle without dawdling, so it is a few seconds shorter.
    let net = Network::build(3, 3, true);
    for ro in &net.routes {
        let rt = ro.ref_min_time_s.unwrap();
        let d = rt - ro.free_flow_s;
        assert!(
            (0.0..=10.0).contains(&d),
            "route {}->{}: ref {} ours {}",
            ro.entrance,
            ro.exit,
            rt,
            ro.free_flow_s
        );
    }
}

#[test]
fn large_grid_route_set() {
    let net = Network::build(5, 7, true);
    let n_ent = 2 * (5 + 7);
    assert_eq!(net.entrances.len(), n_ent);
    assert_eq!(net.routes.len(), n_ent * n_ent);
    for (i, ro) in net.routes.iter().enumerate() {
        let (exit, _) = net
            .walk(ro.entrance as usize, net.route_turns(i as u32))
            .unwrap();
        assert_eq!(exit, ro.exit as usize);
    }
}

/// The reroute cost-to-go tables agree with the generated shortest routes: from every entrance,
/// the cost to every exit is the (signals, turns, lefts) of the generated route.
#[test]
fn cost_to_exit_matches_generated_routes() {
    for (rows, cols) in [(3, 3), (2, 4), (4, 5)] {
        let net = grid_sim::Network::build(rows, cols, false);
        let mut tables = std::collections::HashMap::new();
        for (e, x, turns) in net.shortest_routes() {
            let j = tables.entry(x).or_insert_with(|| net.cost_to_exit(x));
            let ent = &net.entrances[e];
            let s0 = ent.first_sig as usize * 4 + ent.heading as usize;
            let want = ((turns.len() as u32) << 20)
                | ((turns.iter().filter(|&&t| t != 1).count() as u32) << 10)
                | turns.iter().filter(|&&t| t == 2).count() as u32;
            assert_eq!(j[s0], want, "{}x{} entrance {} exit {}", rows, cols, e, x);
            // the best first turn leads along a route of the same cost
            let t = net.best_turn(j, s0, x);
            assert_eq!(net.cost_via(j, s0, t, x), want);
        }
    }
}
