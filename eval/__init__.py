"""Entry points that run evaluations (``python -m eval.sweep``, ``python -m eval.mrclam``) and the
benchmarks (``python eval/bench_*.py``), which print ratios against a baseline run side by side."""
