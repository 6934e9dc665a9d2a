"""sv-bench: learning robot swept volume (SV) and its transfer between robots.

Pipeline, one module (or sub-package) per stage:
robots -> trajectories -> kernels (package ``sv_kernels``) -> sweep -> datasets
-> models -> train / train_batched -> runs (tracking) -> tuning, analysis.
The benchmark harness (tasks, grids, executors, tables, reports, CLI) is ``sv_bench``,
which imports ``sv``; ``sv`` never imports ``sv_bench``.
"""

__version__ = "0.1.0"
