"""The pure-torch sparse convolution against dense conv3d / conv_transpose3d on the densified grid (float64)."""

import torch
import torch.nn.functional as F

from embodiedsplat.full.sparse_conv import (
    KERNEL_2, KERNEL_3, CoordIndex, DownConv3d, SparseVoxels, SubmanifoldConv3d, UpConv3d, scatter_mean, voxelize,
)

G = 8  # dense grid side (even, so stride-2 parents stay inside)


def random_voxels(seed: int, n: int = 120, cin: int = 5, origin=(0, 0, 0)):
    g = torch.Generator().manual_seed(seed)
    flat = torch.randperm(G ** 3, generator=g)[:n]
    coords = torch.stack([flat // (G * G), (flat // G) % G, flat % G], 1) + torch.tensor(origin)
    feats = torch.randn(n, cin, generator=g, dtype=torch.float64)
    return coords, feats


def densify(coords, feats, origin):
    dense = torch.zeros(1, feats.shape[1], G, G, G, dtype=feats.dtype)
    c = coords - torch.tensor(origin)
    dense[0, :, c[:, 0], c[:, 1], c[:, 2]] = feats.T
    return dense


def test_coord_index_finds_present_and_absent():
    coords, _ = random_voxels(0)
    idx = CoordIndex(coords)
    perm = torch.randperm(len(coords))
    assert torch.equal(idx.lookup(coords[perm]), perm)
    absent = torch.tensor([[G + 3, 0, 0], [-5, -5, -5]])
    assert idx.lookup(absent).tolist() == [-1, -1]


def test_submanifold_conv_matches_dense_conv3d_at_active_voxels():
    for origin in ((0, 0, 0), (-4, 2, -6)):  # negative coordinates hash too
        coords, feats = random_voxels(1, cin=4, origin=origin)
        conv = SubmanifoldConv3d(4, 3).double()
        torch.nn.init.normal_(conv.bias)
        out = conv(SparseVoxels(coords, feats)).feats
        # dense weight [C_out, C_in, 3, 3, 3] from ours [27, C_in, C_out] (KERNEL_3 is x-slowest)
        w = conv.weight.detach().permute(2, 1, 0).reshape(3, 4, 3, 3, 3)
        ref = F.conv3d(densify(coords, feats, origin), w, conv.bias.detach(), padding=1)[0]
        c = coords - torch.tensor(origin)
        torch.testing.assert_close(out.detach(), ref[:, c[:, 0], c[:, 1], c[:, 2]].T, rtol=1e-12, atol=1e-12)


def test_down_conv_matches_strided_conv3d():
    coords, feats = random_voxels(2, cin=3)
    conv = DownConv3d(3, 6).double()
    torch.nn.init.normal_(conv.bias)
    y = conv(SparseVoxels(coords, feats))
    assert y.stride == 2
    expect = torch.unique(torch.div(coords, 2, rounding_mode="floor") * 2, dim=0)
    assert torch.equal(y.coords, expect)
    w = conv.weight.detach().permute(2, 1, 0).reshape(6, 3, 2, 2, 2)
    ref = F.conv3d(densify(coords, feats, (0, 0, 0)), w, conv.bias.detach(), stride=2)[0]
    p = y.coords // 2
    torch.testing.assert_close(y.feats.detach(), ref[:, p[:, 0], p[:, 1], p[:, 2]].T, rtol=1e-12, atol=1e-12)


def test_up_conv_matches_conv_transpose3d_on_the_fine_voxels():
    coords, feats = random_voxels(3, n=200, cin=2)
    fine = SparseVoxels(coords, feats)
    coarse = DownConv3d(2, 4).double()(fine)
    up = UpConv3d(4, 3).double()
    torch.nn.init.normal_(up.bias)
    out = up(coarse, fine)
    # dense coarse grid [1, 4, G/2, ...] -> transposed conv weight [C_in, C_out, 2, 2, 2]
    dense = torch.zeros(1, 4, G // 2, G // 2, G // 2, dtype=torch.float64)
    p = coarse.coords // 2
    dense[0, :, p[:, 0], p[:, 1], p[:, 2]] = coarse.feats.detach().T
    w = up.weight.detach().permute(1, 2, 0).reshape(4, 3, 2, 2, 2)
    ref = F.conv_transpose3d(dense, w, up.bias.detach(), stride=2)[0]
    torch.testing.assert_close(out.detach(), ref[:, coords[:, 0], coords[:, 1], coords[:, 2]].T, rtol=1e-12, atol=1e-12)


def test_gradients_match_the_dense_reference():
    coords, feats = random_voxels(4, cin=3)
    feats.requires_grad_(True)
    conv = SubmanifoldConv3d(3, 2).double()
    conv(SparseVoxels(coords, feats)).feats.square().sum().backward()
    dense_in = densify(coords, feats.detach(), (0, 0, 0)).requires_grad_(True)
    w = conv.weight.detach().permute(2, 1, 0).reshape(2, 3, 3, 3, 3).clone().requires_grad_(True)
    ref = F.conv3d(dense_in, w, conv.bias.detach(), padding=1)[0][:, coords[:, 0], coords[:, 1], coords[:, 2]]
    ref.square().sum().backward()
    torch.testing.assert_close(feats.grad, dense_in.grad[0][:, coords[:, 0], coords[:, 1], coords[:, 2]].T)
    torch.testing.assert_close(conv.weight.grad, w.grad.reshape(2, 3, 27).permute(2, 1, 0))


def test_voxelize_and_scatter_mean():
    pts = torch.tensor([[0.01, 0.01, 0.01], [0.04, 0.02, 0.0], [-0.01, 0.0, 0.0], [0.12, 0.0, 0.0]], dtype=torch.float64)
    coords, inv = voxelize(pts, 0.05)
    assert coords.tolist() == [[-1, 0, 0], [0, 0, 0], [2, 0, 0]]
    assert inv.tolist() == [1, 1, 0, 2]
    m = scatter_mean(torch.tensor([[1.0], [3.0], [5.0], [7.0]]), inv, 3)
    assert m[:, 0].tolist() == [5.0, 2.0, 7.0]
    assert KERNEL_3.shape == (27, 3) and KERNEL_2.shape == (8, 3)
