"""One-off commands beside the main flow: weight conversion, learner and env diagnostics, and
the records of results made before records existed."""
