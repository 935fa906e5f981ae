"""Writes tests/data/state_v1_cpu_kernels_{sparse,dense}.pt. Run it with the code of commit a65be05 (before the
backend became a runtime choice: its MapConfig has cpu_kernels): PYTHONPATH=<that checkout>/src python THIS tests/data"""
import sys
import numpy as np, torch
from embodiedsplat import Frame, Intrinsics, MapConfig, OnlineMapper
K = Intrinsics(20.0, 20.0, 11.5, 7.5)
H, W = 16, 24
g = torch.Generator().manual_seed(0)
for mode in ("sparse", "dense"):
    m = OnlineMapper(MapConfig(semantic_mode=mode, warmup_frames=10))
    for z in (2.0, 2.02, 1.5):
        ids = np.zeros((H, W), np.int64); ids[:, W // 2:] = 1; ids[:2] = -1
        pose = np.eye(4); pose[0, 3] = 0.1 * z
        m.add_frame(Frame(np.full((H, W, 3), 90, np.uint8), np.full((H, W), z, np.float32), K, pose,
                          instance_ids=ids, instance_features=torch.randn(2, 4, generator=g), embedding_space="t"))
    st = m.state_dict()
    assert "cpu_kernels" in st["config"]
    torch.save(st, f"{sys.argv[1]}/state_v1_cpu_kernels_{mode}.pt")
    print(mode, len(m), st["config"]["cpu_kernels"])
