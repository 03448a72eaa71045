"""`make bench`: each ``bench_*.py`` module measures a target against a baseline in the same run."""
