"""CARLA leaderboard 1.0 scoring (SPEC 13) of one episode, from its event list.

- RC (route completion): metres completed / the route's length (routes suite, <= 1) or / a
  nominal length (endless suite, may exceed 1);
- IS (infraction score): product over events of 0.50 per pedestrian collision, 0.60 per vehicle
  collision, 0.65 per static collision, 0.70 per red-light run, 0.80 per stop-sign run (bevkit
  has no stop signs; the penalty is kept for completeness), times (1 - the share of distance
  driven outside the route's lanes);
- DS (driving score) = RC x IS.
Route deviation, blocked and timeout end an episode with no extra penalty. Collisions are counted
as the simulator reports them (the same other actor at most once per 5 s).
"""

from __future__ import annotations

from collections import Counter

PENALTIES = {"collision_pedestrian": 0.50, "collision_vehicle": 0.60, "collision_static": 0.65,
             "red_light": 0.70, "stop_sign": 0.80}
COUNTED = tuple(PENALTIES) + ("outside_route_lanes", "route_deviation", "blocked")


def infraction_score(counts: dict, outside_m: float = 0.0, driven_m: float = 0.0) -> float:
    s = 1.0
    for kind, p in PENALTIES.items():
        s *= p ** int(counts.get(kind, 0))
    share = min(1.0, outside_m / driven_m) if driven_m > 0 else 0.0
    return s * (1.0 - share)


def score_episode(events: list[dict], completed_m: float, nominal_m: float,
                  driven_m: float, outside_m: float) -> dict:
    """Scores of one episode. `events`: the simulator's event dicts over the whole episode."""
    counts = Counter(e["type"] for e in events)
    counts = {k: int(counts.get(k, 0)) for k in COUNTED}
    rc = completed_m / nominal_m if nominal_m > 0 else 0.0
    is_ = infraction_score(counts, outside_m, driven_m)
    km = driven_m / 1000.0
    per_km = {k: (counts[k] / km if km > 0 else 0.0) for k in PENALTIES if k != "stop_sign"}
    return {"DS": rc * is_, "RC": rc, "IS": is_, "counts": counts, "per_km": per_km,
            "completed_m": completed_m, "nominal_m": nominal_m, "driven_m": driven_m,
            "outside_m": outside_m,
            "outside_share": (min(1.0, outside_m / driven_m) if driven_m > 0 else 0.0)}


def summarise(episodes: list[dict]) -> dict:
    """Suite scores: plain means over episodes; counts summed; per-km rates over all km."""
    import numpy as np
    if not episodes:
        return {}
    out = {k: float(np.mean([e[k] for e in episodes])) for k in ("DS", "RC", "IS")}
    out.update({f"{k}_std": float(np.std([e[k] for e in episodes])) for k in ("DS", "RC", "IS")})
    counts = Counter()
    for e in episodes:
        counts.update(e["counts"])
    km = sum(e["driven_m"] for e in episodes) / 1000.0
    out["counts"] = {k: int(counts.get(k, 0)) for k in COUNTED}
    out["driven_km"] = km
    out["per_km"] = {k: (counts.get(k, 0) / km if km > 0 else 0.0)
                     for k in PENALTIES if k != "stop_sign"}
    out["episodes"] = len(episodes)
    return out


# Endless suite: RC = metres completed / (duration x NOMINAL_SPEED_MPS). 4 m/s is two thirds of
# the 6 m/s desired speed of the reward: the pace of a driver who keeps 6 m/s and waits at about
# a third of the time at lights and behind traffic, so RC near 1 is a good endless drive.
NOMINAL_SPEED_MPS = 4.0
