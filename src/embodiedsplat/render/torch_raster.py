"""Device-agnostic torch rasterizer (the CUDA path without gsplat; also runs on CPU).

Intersections (Gaussian, tile) are listed by expanding each Gaussian's tile box, sorted once by the
64-bit key ``tile_id << 32 | depth_bits`` (stable, so equal depths keep index order), and then
composited over batches of tiles with similar list lengths: for a chunk of ``chunk`` Gaussians of
every tile in the batch, all 256 pixels of each tile are evaluated at once, transmittance comes
from a cumulative product (seeded with the running T, so it multiplies in the same order as a
sequential loop), and the batch stops as soon as every pixel in it is saturated.
"""

from __future__ import annotations

import torch

from .projection import ALPHA_MAX, ALPHA_MIN, T_MIN, Projected, num_tiles


def _intersections(proj: Projected, tiles_x: int, tile: int):
    """-> (gid [N] int64 sorted by (tile, depth), tile_id [N] int64 in the same order)."""
    rect = proj.rect(tile).long()
    nx = (rect[:, 2] - rect[:, 0] + 1).clamp_min(0)
    ny = (rect[:, 3] - rect[:, 1] + 1).clamp_min(0)
    n = nx * ny  # [M]
    dev = rect.device
    gid = torch.repeat_interleave(torch.arange(rect.shape[0], device=dev), n)
    first = torch.cumsum(n, 0) - n
    local = torch.arange(gid.shape[0], device=dev) - first[gid]
    tx = rect[gid, 0] + local % nx[gid]
    ty = rect[gid, 1] + local // nx[gid]
    tid = ty * tiles_x + tx
    # Depths of visible Gaussians are > near > 0, so their float32 bit patterns sort like the values.
    zbits = proj.depth.contiguous().view(torch.int32).long()[gid]
    order = torch.sort((tid << 32) | zbits, stable=True).indices
    return gid[order], tid[order]


def rasterize_torch(
    proj: Projected,
    opacities: torch.Tensor,  # [M] float32
    colors: torch.Tensor,  # [M, 3] float32
    width: int,
    height: int,
    topk: int = 0,
    tile: int = 16,
    tile_batch: int = 64,
    chunk: int = 128,
):
    """Same contract as :func:`embodiedsplat.render.cpu.rasterize_cpu`, on ``proj``'s device."""
    dev = proj.xy.device
    f32 = torch.float32
    tiles_x, tiles_y = num_tiles(width, height, tile)
    n_tiles = tiles_x * tiles_y
    HW = height * width
    rgb = torch.zeros(HW, 3, dtype=f32, device=dev)
    dsum = torch.zeros(HW, dtype=f32, device=dev)
    alpha_img = torch.zeros(HW, dtype=f32, device=dev)
    ids_img = torch.full((HW, topk), -1, dtype=torch.int32, device=dev)
    w_img = torch.zeros(HW, topk, dtype=f32, device=dev)

    def finish():
        return (
            rgb.reshape(height, width, 3), dsum.reshape(height, width), alpha_img.reshape(height, width),
            ids_img.reshape(height, width, topk), w_img.reshape(height, width, topk),
        )

    gid, tid = _intersections(proj, tiles_x, tile)
    N = gid.shape[0]
    if N == 0:
        return finish()
    counts = torch.bincount(tid, minlength=n_tiles)  # [n_tiles]
    starts = torch.cumsum(counts, 0) - counts

    P = tile * tile
    ly, lx = torch.meshgrid(torch.arange(tile, device=dev), torch.arange(tile, device=dev), indexing="ij")
    t_all = torch.arange(n_tiles, device=dev)
    pix_x = (t_all % tiles_x)[:, None] * tile + lx.reshape(1, P)  # [n_tiles, P]
    pix_y = (t_all // tiles_x)[:, None] * tile + ly.reshape(1, P)
    inside = (pix_x < width) & (pix_y < height)
    pix_lin = torch.where(inside, pix_y * width + pix_x, torch.zeros_like(pix_x))

    xy, conic, r2, z = proj.xy, proj.conic, proj.r2, proj.depth
    op = opacities.to(f32)
    col = colors.to(f32)
    live = torch.nonzero(counts > 0).squeeze(1)
    live = live[torch.argsort(counts[live])]  # similar lengths share a batch: little padding
    ar = torch.arange(chunk, device=dev)
    for b0 in range(0, live.shape[0], tile_batch):
        tb = live[b0 : b0 + tile_batch]  # [B]
        L, S = counts[tb], starts[tb]
        px, py = pix_x[tb].to(f32), pix_y[tb].to(f32)  # [B, P]
        B = tb.shape[0]
        T = torch.ones(B, P, dtype=f32, device=dev)
        done = ~inside[tb]
        acc = torch.zeros(B, P, 3, dtype=f32, device=dev)
        accd = torch.zeros(B, P, dtype=f32, device=dev)
        topw = torch.zeros(B, P, topk, dtype=f32, device=dev)
        topi = torch.full((B, P, topk), -1, dtype=torch.int64, device=dev)
        for c0 in range(0, int(L.max()), chunk):
            j = c0 + ar  # [Lc]
            valid = j[None, :] < L[:, None]  # [B, Lc]
            g = gid[(S[:, None] + j[None, :]).clamp_max(N - 1)]  # [B, Lc]
            dx = px[:, :, None] - xy[g, 0][:, None, :]  # [B, P, Lc]
            dy = py[:, :, None] - xy[g, 1][:, None, :]
            ca, cb, cc = (conic[g, k][:, None, :] for k in range(3))
            q = ca * dx * dx + 2.0 * cb * dx * dy + cc * dy * dy
            a = (op[g][:, None, :] * torch.exp(-0.5 * q)).clamp_max(ALPHA_MAX)
            use = (q <= r2[g][:, None, :]) & (a >= ALPHA_MIN) & valid[:, None, :] & ~done[:, :, None]
            a = torch.where(use, a, torch.zeros_like(a))
            Tc = torch.cumprod(torch.cat([T[:, :, None], 1.0 - a], dim=-1), dim=-1)  # [B, P, Lc + 1]
            T_before, T_after = Tc[..., :-1], Tc[..., 1:]
            inc = use & (T_after >= T_MIN)
            w = torch.where(inc, a * T_before, torch.zeros_like(a))  # [B, P, Lc]
            acc += torch.einsum("bpl,blc->bpc", w, col[g])
            accd += (w * z[g][:, None, :]).sum(-1)
            T = torch.minimum(T, torch.where(inc, T_after, torch.ones_like(T_after)).amin(-1))
            done = done | (use & ~inc).any(-1)
            if topk > 0:
                cw = torch.cat([topw, w], dim=-1)
                ci = torch.cat([topi, g[:, None, :].expand(B, P, -1)], dim=-1)
                topw, sel = torch.topk(cw, topk, dim=-1)
                topi = torch.gather(ci, -1, sel)
            if bool(done.all()):
                break
        m = inside[tb]
        dst = pix_lin[tb][m]
        rgb[dst] = acc[m]
        dsum[dst] = accd[m]
        alpha_img[dst] = 1.0 - T[m]
        if topk > 0:
            topi = torch.where(topw > 0, topi, torch.full_like(topi, -1))
            ids_img[dst] = topi[m].to(torch.int32)
            w_img[dst] = topw[m]
    return finish()
