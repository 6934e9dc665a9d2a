"""sv-bench: learning robot swept volume (SV) and its transfer between robots.

Pipeline, one module (or sub-package) per stage:
robots -> trajectories -> kernels (top-level package) -> sweep -> datasets
-> models -> train -> runs (tracking) -> tasks/grids -> tables/report.
"""

__version__ = "0.1.0"
