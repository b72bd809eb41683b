-- A zone's signal controller: Pressure-Pass (the project's own, the default: pass holders gain
-- without making all-vehicle delay worse than Max-Pressure) or the research's Priority Pass.
ALTER TABLE zone_policies ADD COLUMN controller text NOT NULL DEFAULT 'pressure-pass'
    CHECK (controller IN ('priority-pass', 'pressure-pass'));
