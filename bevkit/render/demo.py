"""Hand-made snapshots for renderer tests, benchmarks and the gallery (no simulator needed)."""

from __future__ import annotations

import numpy as np

from bevkit.geometry import box_corners, boxes_overlap
from bevkit.sim.state import Snapshot
from bevkit.sim.town import Town

VEHICLE_PALETTE = np.array([  # BGR
    [30, 30, 200], [200, 60, 30], [240, 240, 240], [25, 25, 25], [150, 150, 150],
    [40, 160, 40], [20, 200, 230], [110, 60, 20], [60, 100, 160], [180, 130, 60],
    [90, 90, 90], [30, 120, 230]], np.uint8)
SIZES = {0: (4.5, 1.9, 1.5), 1: (5.2, 2.1, 2.1), 2: (8.5, 2.5, 3.4), 3: (1.8, 0.6, 1.75)}


def empty_snapshot(ego_xy=(0.0, 0.0), ego_yaw=0.0, n_lights: int = 0, t: float = 0.0) -> Snapshot:
    z2 = np.zeros((0, 2))
    return Snapshot(
        t=t, ego_xy=np.asarray(ego_xy, float), ego_yaw=float(ego_yaw), ego_speed=0.0,
        ego_size=np.array([4.5, 1.9]), veh_xy=z2, veh_yaw=np.zeros(0), veh_size=z2,
        veh_height=np.zeros(0), veh_colour=np.zeros((0, 3), np.uint8),
        veh_kind=np.zeros(0, np.int64), veh_speed=np.zeros(0), veh_braking=np.zeros(0, bool),
        ped_xy=z2, ped_yaw=np.zeros(0), ped_size=z2, ped_height=np.zeros(0),
        ped_colour=np.zeros((0, 2, 3), np.uint8), light_state=np.zeros(n_lights, np.int64),
        route_xy=z2)


def add_vehicle(snap: Snapshot, xy, yaw, kind: int = 0, colour=(30, 30, 200),
                braking: bool = False) -> Snapshot:
    L, W, H = SIZES[int(kind)]
    snap.veh_xy = np.vstack([snap.veh_xy, np.asarray(xy, float)[None]])
    snap.veh_yaw = np.append(snap.veh_yaw, float(yaw))
    snap.veh_size = np.vstack([snap.veh_size, [[L, W]]])
    snap.veh_height = np.append(snap.veh_height, H)
    snap.veh_colour = np.vstack([snap.veh_colour, np.asarray(colour, np.uint8)[None]])
    snap.veh_kind = np.append(snap.veh_kind, int(kind))
    snap.veh_speed = np.append(snap.veh_speed, 0.0)
    snap.veh_braking = np.append(snap.veh_braking, bool(braking))
    return snap


def ego_at_light(town: Town, light: int = 0, before_m: float = 20.0):
    """Ego pose on the first approach lane of `light`, `before_m` metres before its stop line."""
    lt = town.lights[light]
    lane = lt.approach_lanes[-1]
    s = max(0.0, town.lanes.length[lane] - before_m)
    xy, h = town.lanes.position(np.array([lane]), np.array([s]))
    return xy[0], float(h[0]), lane


def busy_snapshot(town: Town, seed: int = 0, n_vehicles: int = 60, n_pedestrians: int = 100,
                  ego_xy=None, ego_yaw: float | None = None, radius: float = 120.0,
                  light_state=None, t: float = 0.0) -> Snapshot:
    """Vehicles on lanes and pedestrians on sidewalks, near the ego (within `radius` metres
    where possible), without overlaps, deterministic from `seed`."""
    rng = np.random.default_rng(seed)
    if ego_xy is None:
        ego_xy, ego_yaw, _ = ego_at_light(town, 0, 25.0)
    ego_xy = np.asarray(ego_xy, float)
    lanes = town.lanes
    nl = len(lanes)
    snap = empty_snapshot(ego_xy, ego_yaw or 0.0, len(town.lights), t)
    if light_state is None:
        light_state = rng.integers(0, 3, len(town.lights))
    snap.light_state = np.asarray(light_state, np.int64)
    # lanes near the ego, weighted by length
    mid, _ = lanes.position(np.arange(nl), lanes.length / 2)
    near = np.linalg.norm(mid - ego_xy, axis=1) < radius
    cand = np.nonzero(near)[0] if near.any() else np.arange(nl)
    wts = lanes.length[cand] / lanes.length[cand].sum()
    placed = [box_corners(ego_xy[None], np.array([snap.ego_yaw]), np.array([6.0]),
                          np.array([2.5]))[0]]
    tries = 0
    while len(snap.veh_xy) < n_vehicles and tries < n_vehicles * 40:
        tries += 1
        lane = int(rng.choice(cand, p=wts))
        s = float(rng.uniform(0, lanes.length[lane]))
        xy, h = lanes.position(np.array([lane]), np.array([s]))
        if np.linalg.norm(xy[0] - ego_xy) > radius * 1.2:
            continue
        kind = int(rng.choice(4, p=[0.7, 0.15, 0.1, 0.05]))
        L, W, _ = SIZES[kind]
        box = box_corners(xy, h, np.array([L + 1.0]), np.array([W + 0.3]))
        P = np.asarray(placed)
        if boxes_overlap(np.repeat(box, len(P), 0), P).any():
            continue
        placed.append(box[0])
        add_vehicle(snap, xy[0], h[0], kind, VEHICLE_PALETTE[rng.integers(len(VEHICLE_PALETTE))],
                    bool(rng.random() < 0.3))
    snap.veh_speed = rng.uniform(0, 8, len(snap.veh_xy))
    # pedestrians on sidewalk edges
    nodes, edges = town.walk_nodes, town.walk_edges
    side = edges[town.walk_edge_kind == 0]
    emid = nodes[side].mean(1)
    e_near = np.linalg.norm(emid - ego_xy, axis=1) < radius
    ecand = side[e_near] if e_near.any() else side
    k = rng.integers(0, len(ecand), n_pedestrians)
    a = rng.uniform(0, 1, n_pedestrians)[:, None]
    p0, p1 = nodes[ecand[k, 0]], nodes[ecand[k, 1]]
    d = p1 - p0
    yaw = np.arctan2(d[:, 1], d[:, 0]) + np.where(rng.random(n_pedestrians) < 0.5, 0, np.pi)
    nrm = np.stack([-d[:, 1], d[:, 0]], -1) / np.maximum(np.linalg.norm(d, axis=1), 1e-6)[:, None]
    snap.ped_xy = p0 + a * d + nrm * rng.uniform(-0.6, 0.6, (n_pedestrians, 1))
    snap.ped_yaw = yaw
    snap.ped_size = np.stack([rng.uniform(0.25, 0.4, n_pedestrians),
                              rng.uniform(0.45, 0.6, n_pedestrians)], -1)
    snap.ped_height = rng.uniform(1.5, 1.9, n_pedestrians)
    shirts = rng.integers(20, 240, (n_pedestrians, 3))
    trousers = rng.choice(np.array([[40, 30, 20], [120, 60, 30], [30, 30, 30], [90, 110, 130],
                                    [150, 90, 60], [60, 60, 100]]), n_pedestrians)
    snap.ped_colour = np.stack([shirts, trousers], 1).astype(np.uint8)
    return snap
