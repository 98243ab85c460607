"""Entry points: training, benchmarks and studies. Run as ``python -m experiments.<name>``."""
