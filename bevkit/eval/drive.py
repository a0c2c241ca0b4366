"""Closed-loop evaluation of a frozen agent on a fixed, versioned suite (SPEC 13).

`bevkit eval drive --agent NAME_OR_PATH --suite SUITE [--obs PIPELINE] [--workers W]
[--models simplebev=PATH,route=PATH,redlight=PATH] [--video DIR] [--backend ray [--address A]]
--json`; with `--backend ray` the episodes are Ray tasks (docs/scale.md), same scores.

Suites (`SUITES`, version `SUITE_VERSION`; `suite_episodes(name)` lists them): each episode is
(town, world seed, vehicles, pedestrians, weather, duration or route length). Traffic is the
town's evaluation density (ROACH-style: fixed per town, more traffic in the busier towns) and
the weather is fixed per town (`TOWN_WEATHER`; it does not change the BEV, only cameras).

- ``endless``: 6 towns x 4 seeds, endless routes, 1200 s each (the thesis' setting).
  RC = metres completed / (duration x `NOMINAL_SPEED_MPS` = 4 m/s), so RC can exceed 1.
- ``endless-cpu``: 6 towns x 2 seeds, 180 s; ``endless-tiny``: 2 episodes, 20 s.
- ``endless-cpu-x3``: 6 towns x 6 seeds, 180 s, so three times endless-cpu's episodes (its
  first two seeds per town are endless-cpu's): one agent's DS on 12 episodes has a standard
  error of about 0.1, too coarse to tell recipes apart; this one is for a tighter estimate.
- ``routes``: 6 towns x 4 seeds, leaderboard-style start to goal, 500-1500 m, time limit
  length / 2 m/s + 60 s; RC = completed / route length (<= 1).
- ``routes-cpu``: 6 towns x 2 seeds, 200-400 m; ``routes-tiny``: 2 episodes, 60-100 m.

An episode ends at its duration (endless) or goal / time limit (routes), or early on route
deviation (30 m) or blocked (the simulator's rule, 90 s, waiting excused), with no extra
penalty; collisions and red lights are counted and penalised, not terminal. Scores:
`bevkit.eval.scoring`. The agent acts with its Beta mode.

Perception in the loop: a ``pred_*`` pipeline runs the SimpleBEV / route / red-light
checkpoints of ``models`` (defaults `bevkit.env.perception.DEFAULT_MODELS`, overridable with
``--models`` or ``$BEVKIT_MODELS``) inside the env, on the three rendered cameras batched into
one forward, without gradients. The checkpoints are checked before the first episode; each
worker process loads its own copy. The result records ``models`` (path and best.json metric of
each) and ``perception_ms``: mean milliseconds per step of ``render`` (cameras + JPEG round
trip), ``simplebev``, ``route``, ``redlight`` and their ``total``, over all steps of the suite
(per episode in ``episodes[i].perception_ms``).

Each result records the git revision, a hash of bevkit's sources (``code_hash``) and the
numerical platform (``platform``: CPU, torch's CPU capability, library versions). The same agent
on the same suite can score differently after a change to the code, and also on another
machine with the same code (docs/rl.md, "Scores and the machine"), so results that differ in
either are not paired episode for episode.

Resume: with ``--cache DIR`` each finished episode's result is written to
``DIR/FINGERPRINT/episode-NN.json`` as soon as it ends; the fingerprint hashes what the result
depends on (suite, agent weights and metadata, pipeline, perception checkpoints, bevkit's
version and source, the platform). Running the same evaluation again reuses its episodes and
runs only the others, so an interrupted suite continues where it stopped; a different
evaluation (or the same after a code change, or on another platform) gets a folder of its own.
Episodes are seeded, so a resumed suite scores as one run does.
"""

from __future__ import annotations

import functools
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from bevkit import BevkitError
from bevkit.eval.scoring import NOMINAL_SPEED_MPS, score_episode, summarise
from bevkit.sim.layouts import TOWNS

SUITE_VERSION = 1
TOWN_WEATHER = {"Town01": "noon", "Town02": "cloudy", "Town03": "sunset", "Town04": "wet",
                "Town05": "rain", "Town06": "clear"}
ROUTE_SPEED_MPS = 2.0
ROUTE_SLACK_S = 60.0

_SIZES = {  # name: (towns, seeds per town, endless duration s, route length range m)
    "": (TOWNS, 4, 1200.0, (500.0, 1500.0)),
    "-cpu": (TOWNS, 2, 180.0, (200.0, 400.0)),
    "-cpu-x3": (TOWNS, 6, 180.0, (200.0, 400.0)),
    "-tiny": (("Town01", "Town02"), 1, 20.0, (60.0, 100.0)),
}
SUITES = tuple(f"{k}{s}" for k in ("endless", "routes") for s in _SIZES)


def _density(town: str) -> tuple[int, int]:
    from bevkit.sim.layouts import LAYOUTS
    lay = LAYOUTS[town]()
    return int(lay.vehicles[2]), int(lay.pedestrians[2])


def suite_episodes(name: str) -> list[dict]:
    """The fixed episode list of a suite."""
    kind, _, size = name.partition("-")
    size = f"-{size}" if size else ""
    if kind not in ("endless", "routes") or size not in _SIZES:
        raise BevkitError(f"unknown suite '{name}'; choose one of {', '.join(SUITES)}")
    towns, seeds, duration, lengths = _SIZES[size]
    eps = []
    for ti, town in enumerate(towns):
        nv, npd = _density(town)
        if size == "-tiny":
            nv, npd = min(nv, 10), min(npd, 10)
        for k in range(seeds):
            seed = 1000 * (ti + 1) + k + (0 if kind == "endless" else 500)
            ep = {"index": len(eps), "town": town, "seed": seed, "vehicles": nv,
                  "pedestrians": npd, "weather": TOWN_WEATHER[town], "route_mode":
                  "endless" if kind == "endless" else "route"}
            if kind == "endless":
                ep["duration_s"] = duration
            else:
                ep["route_length_m"] = list(lengths)
            eps.append(ep)
    return eps


def suite_hash(name: str) -> str:
    text = json.dumps({"version": SUITE_VERSION, "episodes": suite_episodes(name)},
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def start_episode(agent, episode: dict, obs: str, models=None, expert: bool = False,
                  max_steps: int | None = None):
    """The env of one suite episode, reset to its first observation: (env, obs, info). The
    episode's own length unless ``max_steps`` is given."""
    import torch
    from bevkit.env.roach_env import RoachEnv
    torch.set_num_threads(1)
    env = RoachEnv(preset=agent.env_preset, obs=obs,
                   towns=[episode["town"]], training=False, route_mode=episode["route_mode"],
                   models=models, expert=expert)
    dt = env.cfg.sim.dt
    options = {k: episode[k] for k in ("town", "seed", "vehicles", "pedestrians", "weather",
                                       "route_mode")}
    if episode["route_mode"] == "endless":
        options["max_steps"] = int(round(episode["duration_s"] / dt))
    else:
        options["route_length_m"] = tuple(episode["route_length_m"])
        options["max_steps"] = 10 ** 9  # set below from the planned length
    if max_steps is not None:
        options["max_steps"] = max_steps
    o, info = env.reset(seed=episode["seed"], options=options)
    if episode["route_mode"] == "route" and max_steps is None:
        length = float(len(env.world.route.points))
        env.episode_max_steps = int(round((length / ROUTE_SPEED_MPS + ROUTE_SLACK_S) / dt))
    return env, o, info


def drive_loop(env, o, info, act, on_step=None):
    """Drive ``env`` from its observation ``o`` and ``info`` with ``act(o, info) -> action``
    until the episode ends; ``on_step(action, info)`` after each step. The one episode loop of
    the suite and of the trainer's held-out check. Returns (events, last info, steps, seconds
    spent in ``act``)."""
    events, done, act_s, steps = [], False, 0.0, 0
    while not done:
        t = time.perf_counter()
        a = act(o, info)
        act_s += time.perf_counter() - t
        o, r, term, trunc, info = env.step(a)
        steps += 1
        events += info.get("events", [])
        done = term or trunc
        if on_step is not None:
            on_step(a, info)
    return events, info, steps, act_s


def run_episode(agent_ref: str, episode: dict, obs: str, video: str | None = None,
                models=None) -> dict:
    """Run one suite episode with a frozen agent; returns its scores."""
    from bevkit.agents import load_agent
    from bevkit.env.roach_env import REASONS
    agent = load_agent(agent_ref, obs)
    expert = getattr(agent, "uses_expert", False)   # the autopilot reference driver
    env, o, info = start_episode(agent, episode, obs, models, expert)
    dt = env.cfg.sim.dt
    writer = write_frame = None
    if video:
        from bevkit.render.video import VideoComposer, VideoWriter
        composer = VideoComposer(env.world.town, env.grid, renderer=env.renderer)
        writer = VideoWriter(video, fps=round(1 / dt))

        def write_frame(a, info):
            writer.write(composer.frame(env._snap, env._layers, text=[
                f"acc {a[0]:+.2f} steer {a[1]:+.2f}",
                f"done {info['route_completed_m']:.0f} m"], town_name=episode["town"]))

    act = agent.act if expert else (lambda o, info: agent.act(o))
    t0 = time.perf_counter()
    try:
        events, info, steps, policy_s = drive_loop(env, o, info, act, write_frame)
    finally:
        if writer is not None:
            writer.close()
    w = env.world
    if episode["route_mode"] == "endless":
        nominal = episode["duration_s"] * NOMINAL_SPEED_MPS
        completed = info["route_completed_m"]
    else:
        nominal = float(len(w.route.points) - 1)
        completed = min(info["route_completed_m"], nominal)
    res = score_episode(events, completed, nominal, info["driven_m"], info["outside_m"])
    res.update({k: episode[k] for k in episode})
    res.update({"end": REASONS[info["reason"]] or "timeout", "steps": steps,
                "sim_s": round(steps * dt, 1), "wall_s": round(time.perf_counter() - t0, 2),
                "policy_ms_per_step": round(policy_s / max(1, steps) * 1e3, 3)})
    if env.perception is not None:
        res["perception_ms"] = {k: round(v, 3) for k, v in env.perception.mean_ms().items()}
    if video:
        res["video"] = str(video)
    return res


def _worker(args):
    return run_episode(*args)


def evaluation_fingerprint(agent, suite: str, obs: str, used: dict) -> str:
    """What makes two evaluations' episode results interchangeable (for ``--cache``)."""
    from bevkit import __version__
    h = hashlib.sha256()
    for f in sorted(Path(agent.folder).glob("*")) if Path(agent.folder).is_dir() else []:
        if f.suffix in (".safetensors", ".json") and not f.name.startswith("eval-"):
            h.update(f.name.encode())
            h.update(f.read_bytes())
    key = {"suite": suite, "suite_hash": suite_hash(suite), "agent": agent.name,
           "agent_files": h.hexdigest(), "obs": obs, "models": used, "bevkit": __version__,
           "code": code_hash(), "platform": platform_info()}
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


@functools.cache
def code_hash() -> str:
    """SHA-256 of bevkit's Python sources: any change to the code may change the episodes, so
    results record it (with the git revision) and the episode cache is keyed by it. Read once
    per process: the fingerprint and the result name the code that was loaded."""
    code = hashlib.sha256()
    for f in sorted(Path(__file__).resolve().parents[1].rglob("*.py")):
        code.update(f.read_bytes())
    return code.hexdigest()


@functools.cache
def platform_info() -> dict:
    """The numerical platform of an evaluation. The same code and weights drive some episodes
    differently on another CPU or library build: the policy's actions differ in the last bits,
    and the closed loop amplifies that (docs/rl.md, "Scores and the machine"). So results
    record it, and the episode cache keeps platforms apart."""
    import platform

    import cv2
    import torch
    cpu = platform.processor()
    try:                                 # Linux names the model here; elsewhere keep the above
        cpu = next(line.split(":", 1)[1].strip() for line in
                   Path("/proc/cpuinfo").read_text().splitlines()
                   if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"cpu": cpu or platform.machine(), "machine": platform.machine(),
            "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "torch": torch.__version__, "numpy": np.__version__, "opencv": cv2.__version__,
            "python": platform.python_version()}


class EpisodeCache:
    """Finished episode results of one evaluation, one JSON file each, under a subfolder named
    by the evaluation's fingerprint (so different evaluations never mix; see the module doc)."""

    def __init__(self, folder, fingerprint: str):
        self.folder = Path(folder) / fingerprint
        self.folder.mkdir(parents=True, exist_ok=True)

    def _path(self, index: int) -> Path:
        return self.folder / f"episode-{index:02d}.json"

    def get(self, index: int) -> dict | None:
        p = self._path(index)
        if not p.exists():
            return None
        try:
            return json.loads(p.read_text())
        except json.JSONDecodeError:         # cut off mid-write before the atomic rename
            return None

    def put(self, index: int, result: dict) -> None:
        tmp = self._path(index).with_suffix(".json.part")
        tmp.write_text(json.dumps(result))
        tmp.replace(self._path(index))


def models_for_agent(agent, obs: str, models=None, log=None) -> dict:
    """{kind: path} of the checkpoints to drive ``agent`` with on pipeline ``obs``: those it was
    trained with (its ``agent.json``) when it drives its own pipeline, unless ``$BEVKIT_MODELS``
    or ``models`` name others (then ``log`` is told), else the committed defaults. So a frozen
    agent is evaluated as trained even after the defaults move on."""
    from bevkit.env.perception import resolve_models, trained_models
    from bevkit.env.pipelines import Pipeline
    trained = trained_models(agent.meta) if obs == agent.pipeline else {}
    out = resolve_models(models, trained=trained)
    as_trained = resolve_models(trained=trained)
    for kind in Pipeline(obs).model_kinds:
        if log and kind in trained and Path(out[kind]) != Path(as_trained[kind]):
            log(f"note: agent '{agent.name}' was trained with the {kind} checkpoint "
                f"{trained[kind]}; this evaluation uses {_portable(out[kind])}")
    return out


def evaluate(agent_ref: str, suite: str, obs: str | None = None, workers: int = 1,
             video: str | None = None, video_episodes="0", limit: int | None = None,
             progress: bool = True, models=None, backend: str = "process",
             address: str | None = None, cache: str | None = None) -> dict:
    from bevkit.agents import load_agent
    from bevkit.distributed import check_backend
    check_backend(backend, address)
    if backend == "ray" and video:
        raise BevkitError("--video needs --backend process (Ray workers may write on other "
                          "machines)")
    agent = load_agent(agent_ref)
    obs = obs or agent.pipeline
    agent.check_obs(obs)
    from bevkit.config import get_config
    from bevkit.env.perception import models_in_use
    from bevkit.env.pipelines import Pipeline
    pipe = Pipeline(obs)
    # the checkpoints of a pred_* pipeline, checked against the agent's env before any episode
    cfg = get_config(agent.env_preset)
    models = models_for_agent(agent, obs, models,       # notes on stderr: --json owns stdout
                              log=(lambda m: print(m, file=sys.stderr)) if progress else None)
    used = models_in_use(pipe, cfg, models)
    models = {k: models[k] for k in pipe.model_kinds} or None
    episodes = suite_episodes(suite)
    if limit:
        episodes = episodes[:limit]
    if workers < 1:
        raise BevkitError("--workers must be at least 1")
    chosen = set()
    if video:
        if str(video_episodes) == "all":
            chosen = {e["index"] for e in episodes}
        else:
            try:
                chosen = {int(x) for x in str(video_episodes).split(",") if x.strip()}
            except ValueError:
                raise BevkitError("--video-episodes must be 'all' or indices like 0,3") from None
        Path(video).mkdir(parents=True, exist_ok=True)
    ref = str(agent.folder)
    jobs = [(ref, e, obs, str(Path(video) / f"{suite}-{e['index']:02d}-{e['town']}.mp4")
             if video and e["index"] in chosen else None, models) for e in episodes]
    t0 = time.perf_counter()
    store = EpisodeCache(cache, evaluation_fingerprint(agent, suite, obs, used)) if cache else None
    results: list = [store.get(j[1]["index"]) if store and j[3] is None else None for j in jobs]
    todo = [k for k, r in enumerate(results) if r is None]
    if store and len(todo) < len(jobs):
        print(f"eval {suite}: {len(jobs) - len(todo)} episode(s) from --cache {cache}, "
              f"{len(todo)} to run", file=sys.stderr)

    def finished(k: int, res: dict) -> None:
        results[k] = res
        if store is not None:
            store.put(jobs[k][1]["index"], res)

    from tqdm import tqdm
    desc, pending = f"eval {suite}", [jobs[k] for k in todo]
    if pending and backend == "ray":
        _run_on_ray(pending, workers, address, desc, progress, lambda i, r: finished(todo[i], r))
    elif workers == 1 or len(pending) <= 1:
        for k in tqdm(todo, desc=desc, disable=not progress):
            finished(k, run_episode(*jobs[k]))
    else:
        import multiprocessing as mp
        with mp.get_context("spawn").Pool(min(workers, len(pending))) as pool:
            for k, res in zip(todo, tqdm(pool.imap(_worker, pending), total=len(pending),
                                         desc=desc, disable=not progress)):
                finished(k, res)
    from bevkit.agents import git_revision
    summary = summarise(results)
    summary["policy_ms_per_step"] = float(np.mean([r["policy_ms_per_step"] for r in results]))
    out = {"suite": suite, "suite_version": SUITE_VERSION, "suite_hash": suite_hash(suite),
           "agent": agent.name, "agent_folder": _portable(ref), "obs": obs,
           "trained_obs": agent.pipeline, "mean": summary, "episodes": results,
           "wall_s": round(time.perf_counter() - t0, 1), "workers": workers,
           "backend": backend, "git_revision": git_revision(), "code_hash": code_hash()[:16],
           "platform": platform_info()}
    if used:
        out["models"] = used
        out["perception_ms"] = perception_mean(results)
    out["table"] = format_table(out)
    return out


def _run_on_ray(jobs, workers, address, desc, progress, on_result=None) -> list[dict]:
    """`run_episode` as Ray tasks (re-run when a worker dies); results in suite order, each
    also passed to ``on_result(job index, result)`` as it arrives."""
    from tqdm import tqdm

    from bevkit.distributed import cancel, ray_cluster, remote, result
    with ray_cluster(address, workers) as ray:
        task = remote(ray, run_episode)
        index = {task.remote(*j): k for k, j in enumerate(jobs)}
        results: list = [None] * len(jobs)
        running = list(index)
        with tqdm(total=len(jobs), desc=desc, disable=not progress) as bar:
            try:
                while running:
                    done, running = ray.wait(running, num_returns=1)
                    for ref in done:
                        k = index[ref]
                        results[k] = result(ray, ref, f"episode {jobs[k][1]['index']}")
                        if on_result is not None:
                            on_result(k, results[k])
                        bar.update(1)
            except BaseException:
                cancel(ray, running)
                raise
    return results


def _portable(path: str) -> str:
    """A path for result files: relative to the package for shipped agents, else as given
    (relative to the working directory when inside it), never this machine's absolute path."""
    from bevkit.agents import AGENTS_DIR
    p = Path(path).resolve()
    for base, prefix in ((AGENTS_DIR, "bevkit/agents"), (Path.cwd().resolve(), "")):
        try:
            rel = p.relative_to(base)
        except ValueError:
            continue
        return str(Path(prefix) / rel) if prefix else str(rel)
    return Path(path).name


def format_table(res: dict) -> str:
    lines = [f"{res['agent']} on {res['suite']} (v{res['suite_version']}, obs {res['obs']})",
             f"{'#':>3} {'town':7} {'seed':>5} {'DS':>6} {'RC':>6} {'IS':>6} {'veh':>4} "
             f"{'ped':>4} {'sta':>4} {'red':>4} {'out%':>5} end"]
    for e in res["episodes"]:
        c = e["counts"]
        lines.append(f"{e['index']:3d} {e['town']:7} {e['seed']:5d} {e['DS']:6.3f} "
                     f"{e['RC']:6.3f} {e['IS']:6.3f} {c['collision_vehicle']:4d} "
                     f"{c['collision_pedestrian']:4d} {c['collision_static']:4d} "
                     f"{c['red_light']:4d} {100 * e['outside_share']:5.1f} {e['end']}")
    m = res["mean"]
    if res.get("perception_ms"):
        lines.append("perception ms per step: " + ", ".join(
            f"{k} {v:.1f}" for k, v in res["perception_ms"].items()))
    lines.append(f"mean DS {m['DS']:.3f}  RC {m['RC']:.3f}  IS {m['IS']:.3f}  "
                 f"(std over episodes {m['DS_std']:.3f}, {m['RC_std']:.3f}, {m['IS_std']:.3f}); "
                 f"{m['driven_km']:.2f} km; per km: "
                 + ", ".join(f"{k} {v:.2f}" for k, v in m["per_km"].items()))
    return "\n".join(lines)


def perception_mean(results: list[dict]) -> dict:
    """Mean milliseconds per step of each perception stage over all steps of the episodes."""
    steps = sum(r["steps"] for r in results if "perception_ms" in r)
    keys = [k for r in results for k in r.get("perception_ms", {})]
    return {k: round(sum(r["perception_ms"].get(k, 0.0) * r["steps"] for r in results
                         if "perception_ms" in r) / max(1, steps), 3)
            for k in dict.fromkeys(keys)}


def drive_command(agent: str, suite: str, obs: str | None = None, workers: int = 1,
                  video: str | None = None, video_episodes="0", limit: int | None = None,
                  models=None, backend: str = "process", address: str | None = None,
                  cache: str | None = None) -> dict:
    """What `bevkit eval drive` runs."""
    return evaluate(agent, suite, obs, workers, video, video_episodes, limit, models=models,
                    backend=backend, address=address, cache=cache)
