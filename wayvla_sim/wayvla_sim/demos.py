"""`wayvla-sim-demos`: record scripted demonstrations as rosbag2 (MCAP) episodes.

    wayvla-sim-demos --task pepper_swap --episodes 50 --out data/demos [--seed-start 0]

Runs the task's scripted expert on seeds seed_start, seed_start + 1, ... and writes one bag per
episode (`<out>/<task>_<seed:04d>/`, CONVENTIONS.md): `/joint_states` at 100 Hz, JPEG
`/camera/<cam>/image_raw/compressed` at 10 Hz, `/wayvla/instruction` once, `/wayvla/joint_command`
at every 30 Hz control step, all stamped with simulated time, plus `episode.json`. These are the
topics a real robot gives, so demonstrations recorded on hardware train the same way.
Failed episodes are kept (episode.json says `success: false`) so the success rate stays visible.

On a real robot, record the same five topics (`/joint_states`, the three
`/camera/*/image_raw/compressed`, `/wayvla/instruction`, `/wayvla/joint_command`) into
`<out>/<task>_<seed:04d>/` as MCAP and write the same `episode.json` beside it.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from wayvla_core.data.episode import OBJECTS_FILE
from wayvla_sim.bagio import CAMERAS, EpisodeBagWriter, EpisodeInfo, episode_dir, write_episode_json
from wayvla_sim.realtime import CONTROL_HZ, Schedule

if TYPE_CHECKING:
    from wayvla_sim.scripted import Detours


class RecordingSim:
    """The simulator as the scripted expert sees it, sampling the bag's streams on the sim clock.

    Physics is advanced one step at a time so joint states (100 Hz) and frames (10 Hz) are taken
    at their own instants, between the 30 Hz control steps. Everything else is the wrapped sim's.
    """

    def __init__(self, sim: object, bag: EpisodeBagWriter, joint_hz: float, camera_hz: float,
                 cameras: tuple[str, ...]) -> None:
        self._sim, self._bag, self._cameras = sim, bag, cameras
        self._joint_hz, self._camera_hz = joint_hz, camera_hz
        self.instruction = ""
        self._t0 = 0.0

    def __getattr__(self, name: str) -> object:
        return getattr(self._sim, name)

    def now(self) -> float:
        return self._sim.time - self._t0

    def reset(self, task: str, seed: int) -> str:
        return self.begin(self._sim.reset(task, seed))

    def begin(self, instruction: str) -> str:
        """Start the recording at the sim's current state (the episode's t = 0), e.g. after a policy's takeover."""
        self.instruction = instruction
        self.objects = object_layout(self._sim)
        self._t0 = self._sim.time
        self._joints = Schedule(1.0 / self._joint_hz)
        self._frames = Schedule(1.0 / self._camera_hz)
        self._bag.write_instruction(0.0, self.instruction)
        self.commands: list[np.ndarray] = []
        self._sample()
        return self.instruction

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self._sim.step(1)
            self._sample()

    def _sample(self) -> None:
        t = self.now()
        if self._joints.due(t):
            self._bag.write_joint_state(t, self._sim.joint_positions(), self._sim.joint_velocities())
        if self._frames.due(t):
            for cam in self._cameras:
                self._bag.write_image(t, cam, self._sim.render(cam))

    def record_command(self, step_index: int, command: np.ndarray) -> None:
        self._bag.write_command(self.now(), command)
        self.commands.append(np.asarray(command, np.float64))

    def objects_with_arms(self) -> dict:
        """``objects`` with ``arm_objects``, from the commands recorded since ``begin``."""
        return dict(self.objects, arm_objects=arm_objects(self.objects, np.asarray(self.commands)))


def object_layout(sim: object) -> dict:
    """The task's target objects now, the labels of training's auxiliary localization loss (``objects.json``
    beside an episode's bag; the objects stay where they are until the first grasp): world positions (m), yaws
    (rad) and how many yaws look alike to the gripper (``Task.yaw_symmetry``; 0 = the yaw does not matter)."""
    return _labels(sim, list(sim.task.targets()))


def arm_objects(objects: dict, commands: np.ndarray) -> dict[str, str | None]:
    """``objects.json``'s ``arm_objects``: per arm, the target object (of ``objects``) nearest its TCP where its
    gripper is first commanded closed in the episode's commands [T, action_dim] (None: it never closes), i.e. the
    object the scripted expert gave that arm (shelf_placement: the block whose compartment is on its side)."""
    from wayvla_core.profiles import get_profile
    from wayvla_sim.scripted import grasped_objects

    p = get_profile("dual_arm")
    commands = np.asarray(commands, np.float64).reshape(-1, p.action_dim)  # no commands: [0, action_dim]
    xy = {k: np.asarray(v, np.float64)[:2] for k, v in objects["initial_positions_m"].items()}
    return grasped_objects(commands[:, :p.n_config], p.gripper_closed(commands[:, p.n_config:]), xy)


def _labels(sim: object, names: list[str]) -> dict:
    task, data = sim.task, sim.data
    return {"initial_positions_m": {n: [float(v) for v in data.body(n).xpos] for n in names},
            "initial_yaw_rad": {n: task.body_yaw(data, n) for n in names},
            "yaw_symmetry": {n: int(task.yaw_symmetry(n)) for n in names}}


def scene_layout(sim: object) -> dict:
    """``object_layout``'s format for the vision read-out of labelled layouts: every object a plan must find
    (``Task.scene_objects``, instruction-independent, e.g. all three of shelf_placement's blocks), then where
    things must go (``Task.goals``: boxes, compartments; no yaw), in a fixed order per task."""
    out = _labels(sim, sim.task.scene_objects())
    for n, xyz in sim.task.goals().items():
        out["initial_positions_m"][n] = [float(v) for v in xyz]
        out["yaw_symmetry"][n] = 0
    return out


def write_objects_json(path: Path, objects: dict) -> None:
    (path / OBJECTS_FILE).write_text(json.dumps(objects, indent=1) + "\n")


def annotate_objects(sim: object, out: Path) -> int:
    """Write ``objects.json`` for every episode under ``out`` that lacks one or has one without the yaws (an
    earlier version's; its task and seed from episode.json, the layout from a reset of the sim), and add the
    ``arm_objects`` (from the episode's recorded commands) where a file lacks them, the rest of it kept as it is;
    returns how many were written."""
    from wayvla_core.data.episode import load_episode

    n = 0
    for meta in sorted(out.glob("*/episode.json")):
        f = meta.parent / OBJECTS_FILE
        objects = json.loads(f.read_text()) if f.exists() else {}
        if "initial_yaw_rad" in objects and "arm_objects" in objects:
            continue
        info = json.loads(meta.read_text())
        if "initial_yaw_rad" not in objects:
            if info.get("takeover"):  # its layout is the one at the takeover, not the reset's: nothing to rebuild
                continue
            sim.reset(info["task"], int(info["seed"]))
            objects = object_layout(sim)
        objects["arm_objects"] = arm_objects(objects, load_episode(meta.parent, cameras=()).actions)
        write_objects_json(meta.parent, objects)
        n += 1
    return n


def record_episode(sim: object, task: str, seed: int, out: Path, joint_hz: float = 100.0,
                   camera_hz: float = 10.0, jpeg_quality: int = 90, detours: Detours | None = None,
                   grasp_detours: Detours | None = None) -> EpisodeInfo:
    """Run the scripted expert on (task, seed) and write `<out>/<task>_<seed:04d>/`; returns its metadata.
    ``detours`` / ``grasp_detours``: perturb the places / the approaches as drawn for this seed (recorded in
    ``episode.json``)."""
    from wayvla_sim.scripted import NO_DETOURS, feasible_detours, run_episode

    drawn_place = NO_DETOURS if detours is None else detours.draw(seed)
    drawn_grasp = NO_DETOURS if grasp_detours is None else grasp_detours.draw(seed)
    offsets, grasp_offsets = feasible_detours(sim, task, seed, drawn_place, drawn_grasp)

    path = episode_dir(out, task, seed)
    cameras = tuple(c for c in CAMERAS if c in tuple(getattr(sim, "cameras", CAMERAS)))
    while True:
        with EpisodeBagWriter(path, sim.joint_names, jpeg_quality) as bag:
            rec = RecordingSim(sim, bag, joint_hz, camera_hz, cameras)
            success, steps = run_episode(rec, task, seed, on_step=rec.record_command, detours=offsets,
                                         grasp_detours=grasp_offsets)
        if success or all(o is None for o in (*offsets, *grasp_offsets)):
            break
        # a perturbed demo that fails teaches the failure: this seed is recorded again as a plain demo
        shutil.rmtree(path)
        offsets, grasp_offsets = NO_DETOURS, NO_DETOURS

    def recorded(rule: Detours | None, drawn: tuple) -> list | None:
        return None if rule is None else [None if o is None else [round(float(v), 4) for v in o] for o in drawn]

    info = EpisodeInfo(task=task, seed=seed, success=bool(success), instruction=rec.instruction,
                       control_hz=CONTROL_HZ, steps=int(steps), detours=recorded(detours, offsets),
                       grasp_detours=recorded(grasp_detours, grasp_offsets))
    write_episode_json(path, info)
    write_objects_json(path, rec.objects_with_arms())
    return info


def takeover_steps(seed: int, lo: int, hi: int) -> int:
    """The control steps the policy runs before the expert takes over, drawn per seed in [lo, hi]."""
    return int(np.random.default_rng([seed, 0x7A6E]).integers(lo, hi + 1))


def takeover_dir(out: Path, task: str, seed: int, policy_steps: int) -> Path:
    """A takeover demo's directory: the seed's layout, and the control steps the policy ran first."""
    return Path(out) / f"{task}_{seed:04d}_t{policy_steps:03d}"


def record_takeover_episode(runner, policy: str, task: str, seed: int, policy_steps: int, out: Path,
                            joint_hz: float = 100.0, camera_hz: float = 10.0, jpeg_quality: int = 90
                            ) -> tuple[EpisodeInfo | None, dict]:
    """DAgger's labels on the policy's own states: run ``runner`` (an ``evaluate.EpisodeRunner`` of checkpoint
    ``policy`` whose sim renders every camera) on (task, seed) for ``policy_steps`` control steps, or fewer if it
    closes a gripper where the task's expert plans from open grippers only (``scripted.RESUMES_HELD`` names the
    tasks whose expert also carries on from a grasp), then record the scripted expert from that
    state as an episode, `<out>/<task>_<seed:04d>_t<steps:03d>/`. Returns (its metadata, the policy's episode
    result); no episode (None) when the policy did not hand over (it succeeded or its episode ended in an error)
    or closed a gripper within its first 10 steps."""
    from wayvla_sim.scripted import RESUMES_HELD, run_from_here

    n = runner.profile.n_config
    closes = runner.profile.gripper_closed
    picks_only = task not in RESUMES_HELD

    def until(step: int, cmd: np.ndarray) -> bool:
        return step >= policy_steps or (picks_only and bool(np.any(closes(cmd[n:]))))

    res = runner.run(task, seed, until=until)
    if not res["handed_over"] or res["steps"] < 10:
        return None, res
    sim = runner.sim
    path = takeover_dir(out, task, seed, res["steps"])
    cameras = tuple(c for c in CAMERAS if c in sim.cameras)
    with EpisodeBagWriter(path, sim.joint_names, jpeg_quality) as bag:
        rec = RecordingSim(sim, bag, joint_hz, camera_hz, cameras)
        rec.begin(runner.instruction)
        budget = sim.task.step_budget - res["steps"]
        success, steps = run_from_here(rec, task, on_step=rec.record_command, budget=budget)
    info = EpisodeInfo(task=task, seed=seed, success=bool(success), instruction=rec.instruction,
                       control_hz=CONTROL_HZ, steps=int(steps),
                       takeover={"policy": policy, "policy_steps": int(res["steps"])})
    write_episode_json(path, info)
    write_objects_json(path, rec.objects_with_arms())
    return info, res


def record_takeovers(a: argparse.Namespace, seeds: list[int], fail: Callable[[str], int]) -> int:
    """`--takeover`: one takeover demo per seed whose policy run hands over (its other seeds are counted, not kept)."""
    import torch

    from wayvla_core.policy_spec import PolicySpecError, load_policy
    from wayvla_sim.rollout import EpisodeRunner, RolloutConfig

    lo, hi = a.takeover_steps
    if not 10 <= lo <= hi:
        return fail(f"--takeover-steps needs 10 <= LO <= HI, got {lo} {hi}")
    if a.skip_existing or a.overwrite:
        return fail("--takeover writes new directories named by the policy's steps; --skip-existing / --overwrite "
                    "do not apply (pick another --out)")
    torch.set_num_threads(1)  # one process per task, side by side
    try:
        planner, executor, info = load_policy(a.takeover)
    except PolicySpecError as e:
        return fail(f"--takeover: {e}")
    runner = EpisodeRunner(planner, executor, RolloutConfig(image_size=a.image_size), sim_cameras=CAMERAS)
    a.out.mkdir(parents=True, exist_ok=True)
    kept = 0
    why: dict[str, int] = {}
    bar = tqdm(seeds, desc=f"{a.task} takeovers", unit="episode")
    for seed in bar:
        rec, res = record_takeover_episode(runner, info.spec, a.task, seed, takeover_steps(seed, lo, hi), a.out,
                                           a.joint_rate, a.camera_rate, a.jpeg_quality)
        if rec is None:
            k = "policy succeeded" if res["success"] else res["failure"] or "closed a gripper in 10 steps"
            why[k] = why.get(k, 0) + 1
        elif not rec.success:  # the expert could not finish from there: no label to learn from
            shutil.rmtree(takeover_dir(a.out, task=rec.task, seed=rec.seed, policy_steps=rec.takeover["policy_steps"]))
            why["expert failed"] = why.get("expert failed", 0) + 1
        else:
            kept += 1
        bar.set_postfix(kept=kept)
    skipped = ", ".join(f"{v} {k}" for k, v in sorted(why.items())) or "none"
    print(f"{a.task}: {kept} takeover demos from {a.takeover}, not kept: {skipped}; bags in {a.out}")
    return 0


def _detours(text: str, at: str = "place") -> Detours:
    from wayvla_sim.scripted import Detours  # imports ruckig and the kinematics: only when asked

    try:
        return Detours.parse(text, at)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _grasp_detours(text: str) -> Detours:
    return _detours(text, "grasp")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="wayvla-sim-demos", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", help="task name")
    ap.add_argument("--episodes", type=int, help="number of episodes (consecutive seeds)")
    ap.add_argument("--annotate", action="store_true",
                    help="record nothing: write the missing objects.json (initial object poses) and their "
                         "arm_objects under --out")
    ap.add_argument("--out", type=Path, required=True, help="output directory (one sub-directory per episode)")
    ap.add_argument("--seed-start", type=int, default=0,
                    help="first seed (default 0); seeds must avoid the task's evaluation seeds (refused if not)")
    ap.add_argument("--image-size", type=int, default=224, help="camera image width and height, px")
    ap.add_argument("--camera-rate", type=float, default=10.0, help="images per simulated second, per camera")
    ap.add_argument("--joint-rate", type=float, default=100.0, help="joint states per simulated second")
    ap.add_argument("--jpeg-quality", type=int, default=90, help="JPEG quality, 1..100")
    ap.add_argument("--takeover", metavar="CHECKPOINT", default=None,
                    help="DAgger: run this policy for --takeover-steps, then record the scripted expert from there")
    ap.add_argument("--takeover-steps", type=int, nargs=2, metavar=("LO", "HI"), default=(15, 60),
                    help="policy steps before the handover, drawn per seed in [LO, HI] (earlier at a grasp)")
    ap.add_argument("--place-detours", metavar="PROB:LO:HI", type=_detours, default=None,
                    help="perturbed demos: with probability PROB an arm's carry ends LO..HI m off its place, then "
                         "corrects to it (what to do off-centre, which plain demos never show), e.g. 0.5:0.02:0.06")
    ap.add_argument("--grasp-detours", metavar="PROB:LO:HI", type=_grasp_detours, default=None,
                    help="perturbed demos: with probability PROB an arm's approach stops LO..HI m off its object "
                         "at pre-grasp height, then corrects to over it, e.g. 0.5:0.02:0.05")
    ap.add_argument("--overwrite", action="store_true", help="replace episode directories that exist")
    ap.add_argument("--skip-existing", action="store_true",
                    help="keep complete episodes that exist and record only the others")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    from wayvla_sim.sim import TASKS, DualArmSim

    def fail(msg: str) -> int:
        print(f"wayvla-sim-demos: error: {msg}", file=sys.stderr)
        return 2

    if a.annotate:
        if not a.out.is_dir():
            return fail(f"--out {a.out} is not a directory of episodes")
        n = annotate_objects(DualArmSim(image_size=16, cameras=()), a.out)
        print(f"wayvla-sim-demos: wrote objects.json for {n} episode(s) under {a.out}")
        return 0
    if a.task is None or a.episodes is None:
        return fail("--task and --episodes are needed to record (or pass --annotate)")
    if a.task not in TASKS:
        return fail(f"unknown task {a.task!r}; choose one of {list(TASKS)}")
    if a.episodes < 1 or a.seed_start < 0:
        return fail("--episodes must be >= 1 and --seed-start >= 0")
    if not (16 <= a.image_size <= 1024 and 0 < a.camera_rate <= 60 and 0 < a.joint_rate <= 600
            and 1 <= a.jpeg_quality <= 100):
        return fail("--image-size must lie in [16, 1024], --camera-rate in (0, 60], --joint-rate in (0, 600], "
                    "--jpeg-quality in [1, 100]")
    seeds = list(range(a.seed_start, a.seed_start + a.episodes))
    eval_seeds = {int(s) for s in TASKS[a.task].eval_seeds}
    clash = sorted(set(seeds) & eval_seeds)
    if clash:
        return fail(f"seeds {clash[:5]} are evaluation seeds of {a.task} ({min(eval_seeds)}..{max(eval_seeds)}); "
                    "training on them would leak the benchmark. Pick --seed-start / --episodes outside that range")
    if a.takeover is not None:
        return record_takeovers(a, seeds, fail)
    if a.overwrite and a.skip_existing:
        return fail("--overwrite and --skip-existing contradict each other; pass one")
    if a.skip_existing:  # an interrupted recording has no metadata.yaml: it is recorded again
        kept = [s for s in seeds if (episode_dir(a.out, a.task, s) / "metadata.yaml").exists()]
        seeds = [s for s in seeds if s not in kept]
        print(f"{a.task}: {len(kept)} complete episodes kept, {len(seeds)} to record")
        if not seeds:
            return 0
    existing = [episode_dir(a.out, a.task, s) for s in seeds if episode_dir(a.out, a.task, s).exists()]
    if existing and not (a.overwrite or a.skip_existing):
        return fail(f"{len(existing)} episode directories exist already (first: {existing[0]}); "
                    "pass --overwrite to replace them or pick another --out / --seed-start")
    for path in existing:
        shutil.rmtree(path)
    a.out.mkdir(parents=True, exist_ok=True)
    sim = DualArmSim(image_size=a.image_size)
    n_ok = 0
    bar = tqdm(seeds, desc=f"{a.task} demos", unit="episode")
    for i, seed in enumerate(bar):
        info = record_episode(sim, a.task, seed, a.out, a.joint_rate, a.camera_rate, a.jpeg_quality,
                              a.place_detours, a.grasp_detours)
        n_ok += info.success
        bar.set_postfix(success=f"{n_ok}/{i + 1}", steps=info.steps)
    print(f"{a.task}: {n_ok}/{len(seeds)} episodes succeeded; bags in {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
