"""The six towns (SPEC 4): each a layout (nodes, roads) plus a seed, so fully deterministic.

Shapes echo CARLA's towns at 0.3-2 km across. Densities: (training lo, training hi, evaluation).
"""

from __future__ import annotations

import functools
import math

from bevkit import BevkitError
from bevkit.sim.town import Layout, Node, Road, Town, build_town


def _grid(nx, ny, dx, dy, kind="signal", prefix="n"):
    nodes = {}
    for i in range(nx):
        for j in range(ny):
            nodes[(i, j)] = Node(f"{prefix}{i}{j}", (i * dx, j * dy), kind)
    return nodes


def _grid_roads(nodes, nx, ny, lanes=1, skip=(), lanes_of=None):
    roads = []
    for i in range(nx):
        for j in range(ny):
            for di, dj in ((1, 0), (0, 1)):
                k = (i + di, j + dj)
                if k not in nodes or ((i, j), k) in skip:
                    continue
                n = lanes_of((i, j), k) if lanes_of else lanes
                roads.append(Road(nodes[(i, j)].name, nodes[k].name, n))
    return roads


def town01() -> Layout:
    nodes = _grid(4, 3, 110.0, 100.0)
    # two interior links removed: T-junctions, as in CARLA's Town01
    roads = _grid_roads(nodes, 4, 3, skip={((1, 1), (2, 1)), ((2, 0), (2, 1))})
    return Layout("Town01", 101, "near", list(nodes.values()), roads, (49.0, 8.0, 100.0),
                  vehicles=(20, 50, 40), pedestrians=(30, 90, 60))


def town02() -> Layout:
    nodes = _grid(5, 3, 75.0, 70.0)
    roads = _grid_roads(nodes, 5, 3, skip={((1, 1), (2, 1)), ((3, 0), (3, 1))})
    return Layout("Town02", 102, "near", list(nodes.values()), roads, (49.0, 8.01, 100.0),
                  vehicles=(15, 40, 30), pedestrians=(30, 80, 50))


def town03() -> Layout:
    nodes = _grid(4, 3, 140.0, 130.0)
    nodes[(1, 1)].kind = "roundabout"
    avenues = {(0, 1), (1, 1), (2, 1), (3, 1)}

    def lanes_of(a, b):
        return 2 if (a in avenues and b in avenues) or a[0] == b[0] == 1 else 1

    roads = _grid_roads(nodes, 4, 3, lanes_of=lanes_of)
    for r in roads:  # the outer top and bottom streets curve
        if r.a.endswith("2") and r.b.endswith("2") and r.a != r.b:
            r.bulge = 12.0
        if r.a.endswith("0") and r.b.endswith("0") and r.a[1] != "1":
            r.bulge = -10.0
    return Layout("Town03", 103, "far", list(nodes.values()), roads, (49.0, 8.02, 100.0),
                  vehicles=(30, 70, 60), pedestrians=(40, 120, 100), roundabout_radius=16.0)


def town04() -> Layout:
    ring_r, m = 300.0, 12
    nodes, roads = [], []
    for k in range(m):
        a = 2 * math.pi * k / m
        kind = "signal" if k % 6 == 0 else "yield"  # on/off ramps at k = 3, 9 yield
        nodes.append(Node(f"r{k:02d}", (ring_r * math.cos(a), ring_r * math.sin(a)), kind))
    chord = 2 * ring_r * math.sin(math.pi / m)
    sag = ring_r - math.sqrt(ring_r ** 2 - (chord / 2) ** 2)
    for k in range(m):
        roads.append(Road(nodes[k].name, nodes[(k + 1) % m].name, 2, bulge=-sag))
    inner = _grid(3, 3, 90.0, 90.0, prefix="c")
    for n in inner.values():
        n.xy = (n.xy[0] - 90.0, n.xy[1] - 90.0)
    nodes += list(inner.values())
    roads += _grid_roads(inner, 3, 3)
    # on/off connections between the ring and the town at the four compass points
    for k, (i, j) in ((0, (2, 1)), (3, (1, 2)), (6, (0, 1)), (9, (1, 0))):
        roads.append(Road(nodes[k].name, inner[(i, j)].name, 1))
    # the ring junctions with a branch are T-junctions; the others are smooth bends
    return Layout("Town04", 104, "far", nodes, roads, (49.0, 8.03, 100.0),
                  vehicles=(30, 70, 60), pedestrians=(20, 60, 40))


def town05() -> Layout:
    nodes = _grid(4, 4, 130.0, 120.0)
    roads = _grid_roads(nodes, 4, 4, lanes=2)
    return Layout("Town05", 105, "far", list(nodes.values()), roads, (49.0, 8.04, 100.0),
                  vehicles=(30, 70, 60), pedestrians=(40, 120, 100))


def town06() -> Layout:
    xs = (0.0, 600.0, 1200.0)
    nodes = [Node(f"s{i}", (x, 0.0), "yield" if i == 1 else "signal") for i, x in enumerate(xs)]
    nodes += [Node(f"t{i}", (x, 160.0)) for i, x in enumerate(xs)]
    roads = [Road("s0", "s1", 2), Road("s1", "s2", 2), Road("t0", "t1", 2, bulge=25.0),
             Road("t1", "t2", 2), Road("s0", "t0", 1), Road("s1", "t1", 1), Road("s2", "t2", 1)]
    return Layout("Town06", 106, "far", nodes, roads, (49.0, 8.05, 100.0),
                  vehicles=(30, 70, 60), pedestrians=(10, 40, 30), speed_limit=11.1)


LAYOUTS = {"Town01": town01, "Town02": town02, "Town03": town03, "Town04": town04,
           "Town05": town05, "Town06": town06}
TOWNS = tuple(LAYOUTS)


@functools.lru_cache(maxsize=None)
def get_town(name: str) -> Town:
    """The town of this name, built once per process (deterministic from its layout)."""
    if name not in LAYOUTS:
        raise BevkitError(f"unknown town '{name}'; choose one of {', '.join(TOWNS)}")
    return build_town(LAYOUTS[name]())


def parse_towns(spec: str) -> list[str]:
    """'Town01-Town06', 'Town01,Town03' or 'all' -> list of names."""
    if spec in ("all", "*"):
        return list(TOWNS)
    out = []
    for part in spec.split(","):
        part = part.strip()
        if "-" in part:
            a, b = part.split("-", 1)
            if a not in LAYOUTS or b not in LAYOUTS:
                raise BevkitError(f"unknown town range '{part}'; use e.g. Town01-Town06")
            ia, ib = TOWNS.index(a), TOWNS.index(b)
            out += list(TOWNS[min(ia, ib):max(ia, ib) + 1])
        elif part:
            if part not in LAYOUTS:
                raise BevkitError(f"unknown town '{part}'; choose one of {', '.join(TOWNS)}")
            out.append(part)
    return out
