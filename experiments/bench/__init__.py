"""``make bench``: speed, measured as ratios against a baseline timed in the same run; each writes
``results/bench_<name>.json`` with its record."""
