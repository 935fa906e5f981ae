"""Readers on small fixtures written in the real formats (ScanNet export, NICE-SLAM Replica, TUM), labels PLY."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from embodiedsplat.datasets import (
    LabelledPointCloud,
    ReplicaDataset,
    ScanNetDataset,
    TUMDataset,
    detect_layout,
    open_dataset,
    read_class_list,
    read_labelled_ply,
    write_labelled_ply,
)
from embodiedsplat.errors import FrameError


def _pose(t):
    T = np.eye(4)
    T[:3, 3] = t
    return T


def _write_scannet(root, n=4, bad=(2,)):
    for d in ("color", "depth", "pose", "intrinsic", "label-filt", "instance-filt"):
        (root / d).mkdir(parents=True)
    for i in range(n):
        Image.fromarray(np.full((12, 16, 3), 10 * i, np.uint8)).save(root / "color" / f"{i}.jpg")  # 2x depth res
        Image.fromarray(np.full((6, 8), 1000 + i, np.uint16)).save(root / "depth" / f"{i}.png")
        pose = np.full((4, 4), np.inf) if i in bad else _pose([i, 0, 0])
        np.savetxt(root / "pose" / f"{i}.txt", pose)
        Image.fromarray(np.full((12, 16), 5, np.uint16)).save(root / "label-filt" / f"{i}.png")
        Image.fromarray(np.full((12, 16), 3, np.uint16)).save(root / "instance-filt" / f"{i}.png")
    K = np.eye(4)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = 5.0, 5.0, 3.5, 2.5
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", K)
    np.savetxt(root / "intrinsic" / "intrinsic_color.txt", K * 2)


def test_scannet_reader_skips_bad_poses_and_resizes(tmp_path):
    _write_scannet(tmp_path)
    ds = ScanNetDataset(tmp_path)
    assert ds.frame_ids == [0, 1, 3] and ds.skipped_poses == [2]
    f = ds[2]
    assert f.rgb.shape == (6, 8, 3) and f.depth.shape == (6, 8)
    assert float(f.depth[0, 0]) == pytest.approx(1.003)
    assert f.pose[0, 3].item() == 3.0 and f.intrinsics.fx == 5.0
    sem, ins = ds.labels(0)
    assert sem.shape == (6, 8) and (sem == 5).all() and (ins == 3).all()
    assert ds.index_of_timestamp(ds[1].timestamp) == 1
    assert detect_layout(tmp_path) == "scannet" and len(open_dataset(tmp_path)) == 3
    assert len(ScanNetDataset(tmp_path, step=2)) == 1  # ids 0, 2 -> 2 has a bad pose


def test_replica_reader(tmp_path):
    (tmp_path / "results").mkdir()
    poses = [_pose([0, i, 0]) for i in range(3)]
    np.savetxt(tmp_path / "traj.txt", np.stack([p.reshape(-1) for p in poses]))
    for i in range(3):
        Image.fromarray(np.zeros((4, 6, 3), np.uint8)).save(tmp_path / "results" / f"frame{i:06d}.jpg")
        Image.fromarray(np.full((4, 6), 13107, np.uint16)).save(tmp_path / "results" / f"depth{i:06d}.png")
    ds = open_dataset(tmp_path)
    assert isinstance(ds, ReplicaDataset) and len(ds) == 3
    f = ds[-1]
    assert float(f.depth[0, 0]) == pytest.approx(2.0, rel=1e-4)  # 13107 / 6553.5
    assert f.pose[1, 3].item() == 2.0 and f.intrinsics.fx == 600.0


def test_tum_association_and_quaternions(tmp_path):
    (tmp_path / "rgb").mkdir()
    (tmp_path / "depth").mkdir()
    rgb_lines, depth_lines = ["# color images"], ["# depth maps"]
    for k, t in enumerate([1.00, 1.10, 1.20, 5.0]):  # the last one has no depth nor pose nearby
        Image.fromarray(np.zeros((4, 6, 3), np.uint8)).save(tmp_path / "rgb" / f"{k}.png")
        rgb_lines.append(f"{t:.6f} rgb/{k}.png")
    for k, t in enumerate([1.005, 1.108, 1.195]):
        Image.fromarray(np.full((4, 6), 5000 * (k + 1), np.uint16)).save(tmp_path / "depth" / f"{k}.png")
        depth_lines.append(f"{t:.6f} depth/{k}.png")
    s = np.sqrt(0.5)
    gt = ["# timestamp tx ty tz qx qy qz qw", "0.99 0 0 0 0 0 0 1", "1.01 2 0 0 0 0 0 1",
          f"1.10 0 0 1 0 0 {s:f} {s:f}", "1.20 0 0 0 0 0 0 1"]
    (tmp_path / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (tmp_path / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (tmp_path / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    ds = open_dataset(tmp_path)
    assert isinstance(ds, TUMDataset) and len(ds) == 3 and ds.unmatched == [5.0]
    f0, f1 = ds[0], ds[1]
    assert f0.pose[0, 3].item() == pytest.approx(1.0)  # interpolated halfway between 0.99 and 1.01
    assert float(f1.depth[0, 0]) == pytest.approx(2.0)
    R = f1.pose[:3, :3].numpy()  # 90 degrees about z
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-6) and f1.pose[2, 3].item() == pytest.approx(1.0)


@pytest.mark.parametrize("binary", [True, False])
def test_labelled_ply_round_trip_and_class_list(tmp_path, binary):
    rng = np.random.default_rng(0)
    cloud = LabelledPointCloud(rng.normal(size=(50, 3)), rng.integers(0, 41, 50),
                               rng.integers(0, 255, (50, 3)))
    write_labelled_ply(tmp_path / "gt.ply", cloud, binary=binary)
    back = read_labelled_ply(tmp_path / "gt.ply")
    assert np.allclose(back.points, cloud.points) and (back.labels == cloud.labels).all()
    assert (back.colors == cloud.colors).all()
    (tmp_path / "c.txt").write_text("# nyu40\n1\twall\n28\tshower curtain\n")
    assert read_class_list(tmp_path / "c.txt") == {1: "wall", 28: "shower curtain"}
    (tmp_path / "bad.txt").write_text("wall 1\n")
    with pytest.raises(FrameError, match="expected 'id<TAB>name'"):
        read_class_list(tmp_path / "bad.txt")


def test_unknown_layout_is_a_clear_error(tmp_path):
    with pytest.raises(FrameError, match="unknown layout"):
        open_dataset(tmp_path)


@pytest.mark.data
def test_seven_scenes_through_open_dataset(redkitchen_dir):
    ds = open_dataset(redkitchen_dir)
    assert detect_layout(redkitchen_dir) == "7scenes" and len(ds) == 1000
    assert ds[0].depth.shape == (480, 640)
