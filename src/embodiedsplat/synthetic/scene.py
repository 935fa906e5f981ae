"""Procedural indoor scenes: a room shell plus furniture-like objects, every part an oriented box.

World axes: z up, floor at z = 0, the room spans [0, W] x [0, D] x [0, H]. Every box carries its
NYU40 class id, an object instance id and a part id, so a renderer can output semantic, instance
and part label images. Deterministic for a given seed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# NYU40 ids (ScanNet's nyu40id) of the classes the generator uses.
CLASSES: dict[int, str] = {
    1: "wall", 2: "floor", 3: "cabinet", 4: "bed", 5: "chair", 6: "sofa", 7: "table", 8: "door",
    9: "window", 10: "bookshelf", 11: "picture", 12: "counter", 14: "desk", 16: "curtain",
    18: "pillow", 22: "ceiling", 24: "refrigerator", 25: "television", 33: "toilet", 34: "sink",
    35: "lamp",
}
_ID = {name: cid for cid, name in CLASSES.items()}

# pattern ids of the procedural textures
FLAT, STRIPES, CHECKER, NOISE = 0, 1, 2, 3


@dataclass
class Scene:
    """A set of oriented boxes (yaw about z only) with labels.

    Attributes (B boxes):
        centers: [B, 3] float64 world centres; halves: [B, 3] half extents (local axes);
        yaws: [B] rotation about z (radians, local-to-world).
        classes: [B] int64 NYU40 ids; instances: [B] int64 object ids (1..); parts: [B] int64 (1..).
        albedo: [B, 3] float64 base colour in [0, 1]; pattern: [B] int64; freq: [B] texture frequency.
        part_names: {part id: name}, instance_classes: {instance id: class id}.
        size: room extents (W, D, H) in metres.
    """

    size: tuple[float, float, float]
    centers: np.ndarray
    halves: np.ndarray
    yaws: np.ndarray
    classes: np.ndarray
    instances: np.ndarray
    parts: np.ndarray
    albedo: np.ndarray
    pattern: np.ndarray
    freq: np.ndarray
    part_names: dict[int, str] = field(default_factory=dict)
    instance_classes: dict[int, int] = field(default_factory=dict)
    free_radius: float = 1.0

    @property
    def num_boxes(self) -> int:
        return int(self.centers.shape[0])

    def to_json(self) -> dict:
        return {
            "size": list(self.size),
            "free_radius": self.free_radius,
            "classes": {str(k): v for k, v in CLASSES.items()},
            "instances": {str(k): int(v) for k, v in self.instance_classes.items()},
            "parts": [
                {"id": int(p), "name": self.part_names[int(p)], "instance": int(i), "class": int(c)}
                for p, i, c in zip(self.parts, self.instances, self.classes, strict=True)
            ],
        }


class _Builder:
    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.rows: list[tuple] = []
        self.part_names: dict[int, str] = {}
        self.instance_classes: dict[int, int] = {}
        self._next_inst = 1

    def new_instance(self, cls: str) -> int:
        inst = self._next_inst
        self._next_inst += 1
        self.instance_classes[inst] = _ID[cls]
        return inst

    def box(self, inst: int, cls: str, part: str, center, half, yaw=0.0, color=None, pattern=FLAT, freq=8.0):
        pid = len(self.rows) + 1
        color = self.rng.uniform(0.15, 0.9, 3) if color is None else np.asarray(color, float)
        self.rows.append((np.asarray(center, float), np.asarray(half, float), float(yaw), _ID[cls], inst, pid,
                          np.clip(color, 0, 1), pattern, freq))
        self.part_names[pid] = part

    def object(self, cls: str, parts: list[tuple], origin, yaw: float, base_color=None) -> int:
        """Parts in object-local coordinates (origin on the floor, +y = front) -> world boxes."""
        inst = self.new_instance(cls)
        c, s = np.cos(yaw), np.sin(yaw)
        base = self.rng.uniform(0.15, 0.85, 3) if base_color is None else np.asarray(base_color, float)
        for name, center, half, shade, pattern in parts:
            x, y, z = center
            world = (origin[0] + c * x - s * y, origin[1] + s * x + c * y, z)
            self.box(inst, cls, name, world, half, yaw, base * shade + self.rng.normal(0, 0.03, 3), pattern,
                     float(self.rng.uniform(4, 14)))
        return inst

    def build(self, size, free_radius) -> Scene:
        cols = list(zip(*self.rows, strict=True))
        return Scene(
            size=tuple(float(v) for v in size), centers=np.stack(cols[0]), halves=np.stack(cols[1]),
            yaws=np.asarray(cols[2]), classes=np.asarray(cols[3], np.int64), instances=np.asarray(cols[4], np.int64),
            parts=np.asarray(cols[5], np.int64), albedo=np.stack(cols[6]), pattern=np.asarray(cols[7], np.int64),
            freq=np.asarray(cols[8], float), part_names=self.part_names, instance_classes=self.instance_classes,
            free_radius=float(free_radius),
        )


# ----------------------------------------------------------------------------------------------
# object templates: (part name, local centre, half extents, colour shade, pattern); footprint (w, d)

def _legs(w, d, h, t=0.025, name="leg"):
    return [(name, (sx * (w / 2 - t), sy * (d / 2 - t), h / 2), (t, t, h / 2), 0.6, FLAT)
            for sx in (-1, 1) for sy in (-1, 1)]


def _table(rng, desk=False):
    w, d, h = rng.uniform(1.0, 1.6), rng.uniform(0.6, 0.9), rng.uniform(0.70, 0.78)
    parts = [("top", (0, 0, h - 0.02), (w / 2, d / 2, 0.02), 1.0, STRIPES)]
    if desk:
        parts += [("side panel", (sx * (w / 2 - 0.02), 0, (h - 0.04) / 2), (0.02, d / 2 - 0.02, (h - 0.04) / 2), 0.8,
                   FLAT) for sx in (-1, 1)]
    else:
        parts += _legs(w, d, h - 0.04)
    return parts, (w, d)


def _chair(rng):
    w, seat = rng.uniform(0.42, 0.5), rng.uniform(0.43, 0.48)
    return [("seat", (0, 0, seat), (w / 2, w / 2, 0.03), 1.0, NOISE),
            ("backrest", (0, -w / 2 + 0.03, seat + 0.25), (w / 2, 0.03, 0.22), 0.9, FLAT),
            *_legs(w, w, seat - 0.03, 0.02)], (w, w)


def _sofa(rng):
    w, d = rng.uniform(1.6, 2.2), rng.uniform(0.8, 0.95)
    return [("seat cushion", (0, 0.05, 0.22), (w / 2 - 0.2, d / 2 - 0.1, 0.22), 1.0, NOISE),
            ("backrest", (0, -d / 2 + 0.12, 0.45), (w / 2, 0.12, 0.45), 0.85, NOISE),
            ("armrest", (-w / 2 + 0.1, 0, 0.3), (0.1, d / 2, 0.3), 0.8, NOISE),
            ("armrest", (w / 2 - 0.1, 0, 0.3), (0.1, d / 2, 0.3), 0.8, NOISE)], (w, d)


def _bed(rng):
    w, d = rng.uniform(1.4, 1.8), rng.uniform(1.9, 2.1)
    return [("bed frame", (0, 0, 0.15), (w / 2, d / 2, 0.15), 0.6, STRIPES),
            ("mattress", (0, 0.02, 0.4), (w / 2 - 0.03, d / 2 - 0.05, 0.1), 1.2, NOISE),
            ("headboard", (0, -d / 2 + 0.04, 0.55), (w / 2, 0.04, 0.55), 0.7, STRIPES)], (w, d)


def _cabinet(rng):
    w, d, h = rng.uniform(0.6, 1.2), rng.uniform(0.4, 0.55), rng.uniform(0.7, 1.1)
    return [("cabinet body", (0, 0, h / 2), (w / 2, d / 2, h / 2), 1.0, STRIPES),
            ("cabinet door", (-w / 4, d / 2 + 0.01, h / 2), (w / 4 - 0.01, 0.01, h / 2 - 0.04), 0.85, FLAT),
            ("cabinet door", (w / 4, d / 2 + 0.01, h / 2), (w / 4 - 0.01, 0.01, h / 2 - 0.04), 0.85, FLAT)], (w, d)


def _bookshelf(rng):
    w, d, h = rng.uniform(0.8, 1.2), rng.uniform(0.3, 0.4), rng.uniform(1.6, 2.0)
    parts = [("shelf side", (sx * (w / 2 - 0.02), 0, h / 2), (0.02, d / 2, h / 2), 1.0, STRIPES) for sx in (-1, 1)]
    parts.append(("back panel", (0, -d / 2 + 0.01, h / 2), (w / 2, 0.01, h / 2), 0.7, FLAT))
    n = 5
    for k in range(n):
        z = 0.02 + k * (h - 0.04) / (n - 1)
        parts.append(("shelf board", (0, 0, z), (w / 2 - 0.04, d / 2, 0.015), 1.0, STRIPES))
    for k in range(n - 1):  # rows of books
        z0 = 0.035 + k * (h - 0.04) / (n - 1)
        bw = rng.uniform(0.3, w - 0.2)
        parts.append(("books", (rng.uniform(-(w - 0.1 - bw) / 2, (w - 0.1 - bw) / 2), -0.02, z0 + 0.12),
                      (bw / 2, d / 2 - 0.04, 0.12), 1.4, STRIPES))
    return parts, (w, d)


def _counter(rng):
    w, d = rng.uniform(1.6, 2.6), 0.62
    return [("counter base", (0, -0.01, 0.43), (w / 2 - 0.01, d / 2 - 0.02, 0.43), 0.8, FLAT),
            ("countertop", (0, 0, 0.88), (w / 2, d / 2, 0.02), 1.2, NOISE)], (w, d)


def _fridge(rng):
    w, h = rng.uniform(0.6, 0.8), rng.uniform(1.7, 1.9)
    return [("fridge body", (0, 0, h / 2), (w / 2, 0.33, h / 2), 1.0, FLAT),
            ("fridge door", (0, 0.345, h * 0.7), (w / 2 - 0.01, 0.015, h * 0.29), 0.95, FLAT),
            ("freezer door", (0, 0.345, h * 0.2), (w / 2 - 0.01, 0.015, h * 0.19), 0.95, FLAT)], (w, 0.7)


def _lamp(rng):
    h = rng.uniform(1.3, 1.7)
    return [("lamp base", (0, 0, 0.02), (0.14, 0.14, 0.02), 0.5, FLAT),
            ("lamp pole", (0, 0, h / 2), (0.015, 0.015, h / 2), 0.5, FLAT),
            ("lampshade", (0, 0, h + 0.1), (0.16, 0.16, 0.13), 1.3, NOISE)], (0.3, 0.3)


def _toilet(rng):
    return [("toilet bowl", (0, 0.1, 0.2), (0.19, 0.25, 0.2), 1.0, FLAT),
            ("toilet tank", (0, -0.2, 0.55), (0.2, 0.09, 0.2), 1.0, FLAT)], (0.42, 0.7)


TEMPLATES = {
    "table": lambda r: _table(r), "desk": lambda r: _table(r, desk=True), "chair": _chair, "sofa": _sofa,
    "bed": _bed, "cabinet": _cabinet, "bookshelf": _bookshelf, "counter": _counter, "refrigerator": _fridge,
    "lamp": _lamp, "toilet": _toilet,
}

ROOM_TYPES = {
    "bedroom": ["bed", "cabinet", "desk", "chair", "lamp", "bookshelf", "cabinet"],
    "living": ["sofa", "table", "chair", "chair", "bookshelf", "lamp", "cabinet", "sofa"],
    "office": ["desk", "desk", "chair", "chair", "bookshelf", "cabinet", "lamp", "table"],
    "kitchen": ["counter", "refrigerator", "table", "chair", "chair", "cabinet", "bookshelf"],
    "bathroom": ["toilet", "counter", "cabinet", "cabinet", "bookshelf"],
}


def _place(rng, size, footprint, taken, free_radius, against_wall: bool):
    """Sample (x, y, yaw) for a footprint: backed against a wall facing in, or free-standing."""
    W, D, _ = size
    for _ in range(200):
        w, d = footprint
        if against_wall:
            wall = rng.integers(4)
            yaw = (0.0, np.pi / 2, np.pi, -np.pi / 2)[wall]
            along = (W, D, W, D)[wall]
            t = rng.uniform(w / 2 + 0.05, along - w / 2 - 0.05) if along > w + 0.1 else along / 2
            off = d / 2 + 0.02
            x, y = ((t, off), (W - off, t), (t, D - off), (off, t))[wall]
        else:
            yaw = rng.uniform(-np.pi, np.pi)
            x, y = rng.uniform(0.6, W - 0.6), rng.uniform(0.6, D - 0.6)
        # axis-aligned bounds of the rotated footprint
        c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
        hx, hy = (c * w + s * d) / 2, (s * w + c * d) / 2
        lo, hi = np.array([x - hx, y - hy]), np.array([x + hx, y + hy])
        if (lo < 0.01).any() or hi[0] > W - 0.01 or hi[1] > D - 0.01:
            continue
        centre = np.array([W / 2, D / 2])
        nearest = np.clip(centre, lo, hi)
        if np.linalg.norm(nearest - centre) < free_radius:
            continue
        if any((lo < t_hi + 0.05).all() and (t_lo - 0.05 < hi).all() for t_lo, t_hi in taken):
            continue
        taken.append((lo, hi))
        return x, y, yaw
    return None


def _on_top(b: _Builder, rng, cls: str, parts: list[tuple], host_top: float, x, y, yaw):
    lifted = [(n, (c[0], c[1], c[2] + host_top), h, s, p) for n, c, h, s, p in parts]
    b.object(cls, lifted, (x, y), yaw)


def make_scene(seed: int, room_type: str | None = None) -> Scene:
    """A random room (deterministic in ``seed``); ``room_type`` in :data:`ROOM_TYPES` or random."""
    rng = np.random.default_rng(seed)
    room_type = room_type or list(ROOM_TYPES)[seed % len(ROOM_TYPES)]
    if room_type not in ROOM_TYPES:
        raise ValueError(f"room_type: got {room_type!r}, expected one of {sorted(ROOM_TYPES)}")
    W, D, H = rng.uniform(4.2, 6.0), rng.uniform(3.8, 5.5), rng.uniform(2.6, 3.0)
    size = (W, D, H)
    free = 0.95
    b = _Builder(rng)
    t = 0.1
    wall_color = rng.uniform(0.55, 0.9, 3)
    shell = [((W / 2, -t, H / 2), (W / 2 + t, t, H / 2)), ((W + t, D / 2, H / 2), (t, D / 2 + t, H / 2)),
             ((W / 2, D + t, H / 2), (W / 2 + t, t, H / 2)), ((-t, D / 2, H / 2), (t, D / 2 + t, H / 2))]
    for c, h in shell:
        inst = b.new_instance("wall")
        b.box(inst, "wall", "wall", c, h, color=wall_color * rng.uniform(0.92, 1.05), pattern=NOISE,
              freq=float(rng.uniform(2, 5)))
    b.box(b.new_instance("floor"), "floor", "floor", (W / 2, D / 2, -t), (W / 2 + t, D / 2 + t, t),
          color=rng.uniform(0.3, 0.7, 3), pattern=CHECKER if rng.random() < 0.5 else STRIPES, freq=2.0)
    b.box(b.new_instance("ceiling"), "ceiling", "ceiling", (W / 2, D / 2, H + t), (W / 2 + t, D / 2 + t, t),
          color=rng.uniform(0.8, 0.95, 3), pattern=NOISE, freq=1.5)

    # wall-mounted items: (class, width, height, bottom, thickness)
    mounts = [("door", 0.9, 2.05, 0.0, 0.03), ("window", rng.uniform(1.0, 1.6), 1.1, 0.9, 0.02),
              ("picture", rng.uniform(0.4, 0.8), rng.uniform(0.3, 0.6), 1.4, 0.015),
              ("picture", rng.uniform(0.4, 0.8), rng.uniform(0.3, 0.6), 1.4, 0.015)]
    if rng.random() < 0.6:
        mounts.insert(2, ("window", rng.uniform(0.8, 1.4), 1.1, 0.9, 0.02))
    used: dict[int, list[tuple[float, float]]] = {k: [] for k in range(4)}
    for cls, w, h, z0, th in mounts:
        for _ in range(50):
            wall = int(rng.integers(4))
            along = (W, D, W, D)[wall]
            extra = 0.6 if cls == "window" else 0.0  # room for curtains
            if along < w + 2 * extra + 0.3:
                continue
            s = rng.uniform(w / 2 + extra + 0.1, along - w / 2 - extra - 0.1)
            if any(abs(s - u) < (w + ww) / 2 + extra + 0.15 for u, ww in used[wall]):
                continue
            used[wall].append((s, w + 2 * extra))
            yaw = (0.0, np.pi / 2, np.pi, -np.pi / 2)[wall]
            x, y = ((s, 0.0), (W, s), (s, D), (0.0, s))[wall]
            parts = [(cls, (0, th, z0 + h / 2), (w / 2, th, h / 2), 1.0, FLAT if cls != "picture" else NOISE)]
            b.object(cls, parts, (x, y), yaw)
            if cls == "window":
                cc = rng.uniform(0.2, 0.9, 3)
                for side in (-1, 1):
                    b.object("curtain", [("curtain", (side * (w / 2 + 0.25), 0.07, 1.35), (0.25, 0.03, 1.15),
                                          1.0, STRIPES)], (x, y), yaw, base_color=cc)
            break

    taken: list[tuple[np.ndarray, np.ndarray]] = []
    for cls in ROOM_TYPES[room_type]:
        parts, fp = TEMPLATES[cls](rng)
        wall_side = cls not in ("table", "chair") or rng.random() < 0.4
        placed = _place(rng, size, fp, taken, free, wall_side)
        if placed is None:
            continue
        x, y, yaw = placed
        b.object(cls, parts, (x, y), yaw)
        top = max(c[2] + h[2] for _, c, h, _, _ in parts)
        if cls == "bed":  # pillows on the bed, at the headboard end
            for side in (-1, 1):
                pw = fp[0] / 4 - 0.05
                _on_top(b, rng, "pillow", [("pillow", (side * fp[0] / 4, -fp[1] / 2 + 0.3, 0.07), (pw, 0.18, 0.07),
                                            1.1, NOISE)], 0.5, *_rot(x, y, yaw, 0, 0), yaw)
        elif cls == "desk" or (cls == "cabinet" and rng.random() < 0.5):  # a monitor / television on top
            sw = rng.uniform(0.45, 0.7)
            tv = [("stand", (0, -0.05, 0.05), (0.1, 0.08, 0.05), 0.3, FLAT),
                  ("screen", (0, -0.05, 0.1 + sw * 0.3), (sw / 2, 0.025, sw * 0.3), 0.15, FLAT)]
            _on_top(b, rng, "television", tv, top, *_rot(x, y, yaw, 0, 0), yaw)
        elif cls == "counter":
            sx = rng.uniform(-fp[0] / 4, fp[0] / 4)
            _on_top(b, rng, "sink", [("sink basin", (0, 0, 0.06), (0.28, 0.22, 0.06), 1.0, FLAT)], top,
                    *_rot(x, y, yaw, sx, 0.02), yaw)
    return b.build(size, free)


def _rot(x, y, yaw, lx, ly):
    c, s = np.cos(yaw), np.sin(yaw)
    return x + c * lx - s * ly, y + s * lx + c * ly
