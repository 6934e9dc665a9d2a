"""SV datasets: storage format (store), generation with the Warp engine (generate)."""

from .store import INPUT_COLS, Dataset, load, sv_column, verify, write_dataset

__all__ = ["INPUT_COLS", "Dataset", "load", "sv_column", "verify", "write_dataset"]
