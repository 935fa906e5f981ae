"""Export and persistence: the standard 3DGS PLY (INRIA layout), the compact ``.splat`` records and
checksummed map snapshots."""

from .ply import SH_C0, gaussians_to_ply_table, read_ply, write_ply, write_ply_table
from .snapshot import load_snapshot, save_snapshot
from .splat import SPLAT_DTYPE, gaussians_to_splat_records, read_splat, write_splat, write_splat_records

__all__ = ["SH_C0", "SPLAT_DTYPE", "gaussians_to_ply_table", "gaussians_to_splat_records", "load_snapshot",
           "read_ply", "read_splat", "save_snapshot", "write_ply", "write_ply_table", "write_splat",
           "write_splat_records"]
