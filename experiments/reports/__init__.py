"""What ``make tables`` builds from the run directories: the tables, their intervals and the
figures (``experiments.aggregate`` is the command)."""
