"""What the world looks like at one instant: the contract between the simulator and everything
that draws or records it (BEV, cameras, datasets). Plain arrays in the world frame."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

VEHICLE_KINDS = ("car", "van", "truck", "bicycle")


@dataclass
class Snapshot:
    t: float
    ego_xy: np.ndarray          # (2,) reference point: footprint centre (see geometry.py)
    ego_yaw: float
    ego_speed: float
    ego_size: np.ndarray        # (2,) length, width
    veh_xy: np.ndarray          # (V, 2) other vehicles (the ego is not among them)
    veh_yaw: np.ndarray         # (V,)
    veh_size: np.ndarray        # (V, 2) length, width
    veh_height: np.ndarray      # (V,)
    veh_colour: np.ndarray      # (V, 3) uint8 BGR body colour
    veh_kind: np.ndarray        # (V,) index into VEHICLE_KINDS
    veh_speed: np.ndarray       # (V,)
    veh_braking: np.ndarray     # (V,) bool, brake lights on
    ped_xy: np.ndarray          # (P, 2)
    ped_yaw: np.ndarray         # (P,)
    ped_size: np.ndarray        # (P, 2) length (depth), width of the body
    ped_height: np.ndarray      # (P,)
    ped_colour: np.ndarray      # (P, 2, 3) uint8 BGR shirt, trousers
    light_state: np.ndarray     # (n_lights,) 0 green, 1 yellow, 2 red
    route_xy: np.ndarray        # (K, 2) dense route ahead of the ego, 1 m spacing
    affected_by_red: bool = False
