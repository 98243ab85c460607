"""The paper's studies of a trained run (Tables 3 to 5): each a command that writes
``study_<name>.json`` into the run directory."""
