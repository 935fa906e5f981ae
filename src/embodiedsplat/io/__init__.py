"""Export and persistence: the standard 3DGS PLY (INRIA layout) and checksummed map snapshots."""

from .ply import SH_C0, gaussians_to_ply_table, read_ply, write_ply
from .snapshot import load_snapshot, save_snapshot

__all__ = ["SH_C0", "gaussians_to_ply_table", "load_snapshot", "read_ply", "save_snapshot", "write_ply"]
