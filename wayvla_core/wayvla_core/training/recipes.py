"""The named registry of training stages: the bundled default's whole recipe, one object per run.

Each ``Stage`` names its parent (``config.init.parent``: the run it starts from) and its data by rule (e.g.
``Demos("pepper_banana", 512)``: seeds 100..611 as ``wayvla-sim-demos`` records them), and runs as one or more
segments: learning-rate schedules resumed one after another (``"900 2100"``: a 900-step schedule, then resumed
with a 2100-step one, the rate rising again; ``"2400@1600"``: a 2400-step schedule stopped at step 1600). A stage
with ``average`` is the mean of those stages' weights (``wayvla-average``) instead of a training run.

    wayvla-train visobj --data data/demos --runs runs/policy      # one stage (its parent's run must exist)
    make policy                                                    # the bundle's stages, then its export

``BUNDLE`` is the stage exported as ``wayvla_core/wayvla_core/checkpoints/default``; ``history`` writes a stage's
chain as a checkpoint records it (``trained_from``), ``provenance`` the metadata every checkpoint of a stage gets.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace

from wayvla_core.training.config import (
    Augmentation,
    ConfigError,
    DataSpec,
    Demos,
    InitSpec,
    Layouts,
    ModelSpec,
    Optimizer,
    PlanLayouts,
    ReadOuts,
    Schedule,
    Takeovers,
    Trainable,
    TrainConfig,
    describe_demos,
)

TASKS = ("pepper_banana", "pepper_swap", "shelf_placement")
BUNDLE = "visfz_mt2_rv_mix2"  # make policy exports this stage as the bundled default
RESETPLANS = "visfz_mt2_rp"  # the bundle before it, committed at RESETPLANS_REV, which its chain starts from
RESETPLANS_REV = "a43988b"  # a git revision whose committed bundled default is RESETPLANS's fp16 export
MULTITASK2 = "visfz_mt2"  # the bundle before that, committed at MULTITASK2_REV, which it starts from
MULTITASK2_REV = "44c8f72"  # a git revision whose committed bundled default is MULTITASK2's fp16 export
DETOURS = (0.5, 0.02, 0.06)  # pepper_swap demos: half the carries stop 2-6 cm off the place, then correct
MULTITASK = "visfz_mt"  # the bundle before that one (the first on the three tasks), which MULTITASK2 starts from
MULTITASK_REV = "05cae1a"  # a git revision whose committed bundled default is MULTITASK's fp16 export
SPECIALIST = "visfz_pbonly"  # the first bundle (pepper_banana alone), which MULTITASK starts from
SPECIALIST_REV = "9bf2d34"  # a git revision whose committed bundled default is SPECIALIST's fp16 export


@dataclass(frozen=True)
class Segment:
    steps: int  # the schedule's length
    stop_at: int | None = None  # where this segment ends in it (None: its end)

    @property
    def end(self) -> int:
        return self.steps if self.stop_at is None else self.stop_at

    def __str__(self) -> str:
        return str(self.steps) if self.stop_at is None else f"{self.steps}@{self.stop_at}"


def segments(text: str) -> tuple[Segment, ...]:
    """``"800 2400@1600"`` -> (Segment(800), Segment(2400, 1600))."""
    out = []
    for word in text.split():
        m = re.fullmatch(r"(\d+)(?:@(\d+))?", word)
        if not m:
            raise ConfigError(f"segment {word!r}: STEPS or STEPS@STOP")
        out.append(Segment(int(m[1]), int(m[2]) if m[2] else None))
    return tuple(out)


@dataclass(frozen=True)
class Stage:
    """One run of the recipe: ``config`` (data by rule, init by parent; ``out`` and the parent's checkpoint are
    filled in when it runs, its schedule's steps / stop_at per segment) trained segment by segment, or the mean
    of the ``average`` stages' weights."""

    name: str
    config: TrainConfig | None = None
    segments: tuple[Segment, ...] = ()
    average: tuple[str, ...] = ()
    why: str = ""  # one line: what the stage is for

    def __post_init__(self) -> None:
        if self.average:
            if self.config is not None or self.segments or len(self.average) < 2:
                raise ConfigError(f"stage {self.name}: an average of two or more stages, with no config")
            return
        if self.config is None or not self.segments:
            raise ConfigError(f"stage {self.name}: a config and at least one segment")
        ends = [s.end for s in self.segments]
        if any(b <= a for a, b in zip(ends, ends[1:], strict=False)):
            raise ConfigError(f"stage {self.name}: every segment must end past the one before ({self.schedule})")
        for s in self.segments:  # each segment is a valid config of its own
            self.segment_config(s)

    @property
    def parent(self) -> str | None:
        """The stage whose weights this one starts from (an average: its last input)."""
        return self.average[-1] if self.average else self.config.init.parent

    @property
    def parents(self) -> tuple[str, ...]:
        """The stages that must run before this one (none where the parent's export is a committed bundle)."""
        if self.config is not None and self.config.init.committed:
            return ()
        return self.average or ((self.parent,) if self.parent else ())

    @property
    def schedule(self) -> str:
        return " ".join(map(str, self.segments))

    @property
    def end(self) -> int:
        """The step the stage ends at (0 for an average)."""
        return self.segments[-1].end if self.segments else 0

    def segment_config(self, seg: Segment) -> TrainConfig:
        return self.config.with_(**{"schedule.steps": seg.steps, "schedule.stop_at": seg.stop_at})


# --- the bundled default's recipe ----------------------------------------------------------------------------
def per_task(n: int, tasks: tuple[str, ...] = TASKS) -> tuple[Demos, ...]:
    return tuple(Demos(t, n) for t in tasks)


def _train(name: str, segs: str, why: str, **sections) -> Stage:
    seg = segments(segs)
    sections.setdefault("model", ModelSpec("small", decoder="block_ar", conditioning="ngm"))
    sch = sections.pop("schedule", Schedule())
    sections["schedule"] = replace(sch, steps=seg[-1].steps, stop_at=seg[-1].stop_at)
    return Stage(name, TrainConfig(**sections), seg, why=why)


def _bundle() -> tuple[Stage, ...]:
    b16 = dict(batch_planner=16, batch_expert=16)
    demos128, demos256, demos512 = (DataSpec(demos=per_task(n)) for n in (128, 256, 512))
    every25 = Schedule(save_every=25, val_every=100, val_batches=4)
    stages = [
        _train(f"{dec}_{cond}", "2200", "the paper's three variants on the same data, init, seed and steps",
               data=demos128, model=ModelSpec("small", decoder=dec, conditioning=cond),
               optim=Optimizer(lr=1e-3, **b16), schedule=every25, threads=1)
        for dec, cond in (("token_ar", "suffix"), ("block_ar", "suffix"), ("block_ar", "ngm"))
    ]
    stages.append(_train("block_ar_ngm_default", "3000", "block_ar_ngm trained on, on more layouts",
                         data=demos256, init=InitSpec(parent="block_ar_ngm"), optim=Optimizer(lr=5e-4, **b16),
                         schedule=every25))
    noise = dict(state_noise_prob=0.5, state_noise_bins=12)
    objects = ReadOuts(object_weight=3, object_vision_weight=3)
    first = replace(objects, object_first_block=True)
    stages += [
        _train("visobj", "900 2100", "the objects' positions read off the plan positions and the images",
               data=demos256, init=InitSpec(parent="block_ar_ngm_default", from_export=True),
               optim=Optimizer(lr=5e-4, **b16), readouts=objects,
               augment=Augmentation(**noise, plan_noise_prob=0.5, plan_noise_bins=12, first_window_frac=0.5),
               schedule=Schedule(save_every=50, val_every=300, val_batches=2)),
        _train("firstwin", "800 2400@1600", "first windows only, the objects read from the first plan block",
               data=demos256, init=InitSpec(parent="visobj"), optim=Optimizer(lr=3e-4, warmup=20, **b16),
               readouts=first,
               augment=Augmentation(**noise, plan_noise_prob=0.5, plan_noise_bins=12, first_window_frac=1.0),
               schedule=Schedule(save_every=100, val_every=400)),
        _train("selffeed", "1200 2700 3900", "all windows again, half of them fed the planner's own blocks",
               data=demos256, init=InitSpec(parent="firstwin"), optim=Optimizer(lr=3e-4, warmup=20, **b16),
               readouts=first, augment=Augmentation(**noise, first_window_frac=0.5, self_feed_prob=0.5),
               schedule=Schedule(save_every=100, val_every=400)),
    ]
    yaw = dict(object_yaw_weight=1, object_yaw_names=("banana",))  # the banana's yaw picks the right wrist's branch
    stages.append(_train(
        "vision", "5000", "the vision encoder alone on labelled layouts (the planner's own never learned the yaws)",
        data=replace(demos512, layouts=Layouts(TASKS, 8000)), init=InitSpec(parent="selffeed", keep_stats=True),
        trainable=Trainable(vision_only=True), readouts=ReadOuts(object_vision_weight=1, object_frames=128, **yaw),
        optim=Optimizer(lr=1e-3, warmup=50, **b16), schedule=Schedule(val_every=500), threads=2))

    def frozen(name: str, schedule: str, parent: str, why: str, data: DataSpec = demos512, seed: int = 0,
               self_feed: float = 1.0, from_export: bool = False, committed: str | None = None,
               model: ModelSpec = ModelSpec("small", decoder="block_ar", conditioning="ngm"),
               object_order: str = "task", heads_from_init: bool = False) -> Stage:
        """The planner and expert on the vision stage's encoder, kept frozen (a suffix ``model``: the parent's
        NGM route left out; ``heads_from_init``: the read-out heads the parent's run trained)."""
        return _train(name, schedule, why, data=data, seed=seed, threads=2, model=model,
                      init=InitSpec(parent=parent, keep_stats=True, from_export=from_export, committed=committed,
                                    drop_ngm=model.conditioning == "suffix"),
                      trainable=Trainable(freeze_vision=True), optim=Optimizer(lr=3e-4, warmup=20, **b16),
                      augment=Augmentation(**noise, first_window_frac=0.5, self_feed_prob=self_feed),
                      readouts=ReadOuts(object_weight=3, object_first_block=True, object_order=object_order,
                                        heads_from_init=heads_from_init, **yaw))

    focus = DataSpec(demos=(Demos("pepper_banana", 512), Demos("pepper_swap", 256)))
    mt2_demos = DataSpec(demos=(Demos("pepper_banana", 256), Demos("pepper_swap", 512), Demos("shelf_placement", 128)))
    dt_demos = replace(mt2_demos, demos=(*mt2_demos.demos, Demos("pepper_swap", 384, 7000, DETOURS)))
    dt2_demos = replace(dt_demos, demos=(*dt_demos.demos, Demos("pepper_banana", 256, 7000, DETOURS)))
    sg_demos = replace(mt2_demos, demos=(*mt2_demos.demos, Demos("shelf_placement", 384, 7000, DETOURS, "grasp")))
    stages += [
        frozen("visfz", "1500", "vision", "the planner and expert on that encoder, frozen", self_feed=0.5),
        frozen("visfz_sf1", "1500", "visfz", "every planner window fed its own decoded blocks"),
        frozen("visfz_sf2", "2000", "visfz_sf1", "more of it in another batch order", seed=1),
        frozen("visfz_pb", "2000", "visfz_sf2", "pepper_banana's demos and half as many of pepper_swap's", data=focus),
        frozen("visfz_pb2", "1500", "visfz_pb", "more of it in another batch order", data=focus, seed=1),
        Stage("visfz_pb_avg", average=("visfz_pb", "visfz_pb2"), why="the mean of the two focus runs' weights"),
        frozen(SPECIALIST, "1500", "visfz_pb_avg", "the mean's fp16 export on pepper_banana's demos alone",
               data=DataSpec(demos=(Demos("pepper_banana", 512),)), seed=2, from_export=True),
        # the bundles committed at SPECIALIST_REV and MULTITASK_REV are those stages' exports: the stages after
        # them start from git, not from the chain
        frozen(MULTITASK, "1500", SPECIALIST, "the pepper_banana specialist on 256 demos of each of the three tasks",
               data=demos256, seed=3, from_export=True, committed=SPECIALIST_REV),
        # tried because pepper_swap's second pepper seldom ended let go on its plate (the cause, measured after:
        # the planner's place waypoints, docs/experiments/multitask.md); shelf's blocks are not seen at 56 px
        frozen(MULTITASK2, "1500", MULTITASK, "visfz_mt on pepper_swap's 512 demos, 256 of pepper_banana's, 128 of "
               "shelf_placement's", data=mt2_demos, seed=4, from_export=True, committed=MULTITASK_REV),
        # pepper_swap's releases land where the arm is when their plan is decoded, off the demos' states
        # (docs/experiments/multitask.md): DAgger's labels there, handed over mid-carry. Measured: tuning seeds
        # 38 + 32 / 50 against visfz_mt2's 43 + 30, not bundled (docs/experiments/dagger.md)
        frozen("visfz_mt2_dg", "1500", MULTITASK2, "visfz_mt2 on its demos and pepper_swap takeovers of its own "
               "after 130-320 steps", data=replace(mt2_demos, takeovers=(
                   Takeovers("pepper_swap", 400, 6000, MULTITASK2, (130, 320)),)),
               seed=5, from_export=True, committed=MULTITASK2_REV),
        # the same states by construction, cheaper than takeovers: half the demos' carries stop 2-6 cm off the
        # plate, then correct (DART-style; wayvla-sim-demos --place-detours). Measured: tuning seeds 36 + 41 / 50
        # against visfz_mt2's 43 + 30 (docs/experiments/multitask.md)
        frozen("visfz_mt2_dt", "1500", MULTITASK2, "visfz_mt2 on its demos and 384 pepper_swap demos whose "
               "places are detoured", data=dt_demos, seed=6, from_export=True, committed=MULTITASK2_REV),
        # pepper_banana lost what pepper_swap gained (a smaller share of the data, and its banana placed off its
        # box): its own detoured demos too
        frozen("visfz_mt2_dt2", "1500", "visfz_mt2_dt", "visfz_mt2_dt on its demos and 256 pepper_banana demos "
               "whose places are detoured", data=dt2_demos, seed=7, from_export=True),
        # measured: 34 + 44 / 50, the banana lost again. Weights of one lineage averaged keep much of each (the
        # focus runs' mean above): the bundle's and the detoured run's
        Stage("visfz_mt2_soup", average=(MULTITASK2, "visfz_mt2_dt2"),
              why="the mean of visfz_mt2's weights (pepper_banana) and visfz_mt2_dt2's (pepper_swap)"),
        # measured: 38 + 41 / 50. Then two parts of visfz_mt2's weights to one of visfz_mt2_dt2's (an input named
        # twice), measured: 44 + 34 / 50. Neither mean bundled (docs/experiments/multitask.md)
        Stage("visfz_mt2_soup21", average=(MULTITASK2, MULTITASK2, "visfz_mt2_dt2"),
              why="two parts visfz_mt2's weights, one part visfz_mt2_dt2's"),
        # between the two: three parts to two, the same rule fixed before it ran; measured: 40 + 34 / 50, not
        # bundled
        Stage("visfz_mt2_soup32", average=(MULTITASK2, MULTITASK2, MULTITASK2, "visfz_mt2_dt2", "visfz_mt2_dt2"),
              why="three parts visfz_mt2's weights, two parts visfz_mt2_dt2's"),
        # both tasks' detoured demos in one run from visfz_mt2's export, not from a run that already lost pepper_banana
        # episodes (visfz_mt2_dt2 came from visfz_mt2_dt); the same rule. Measured: 35 + 38 / 50, not bundled
        frozen("visfz_mt2_dtb", "1500", MULTITASK2, "visfz_mt2 on its demos and both pepper tasks' detoured demos",
               data=dt2_demos, seed=8, from_export=True, committed=MULTITASK2_REV),
    ]
    # shelf_placement fails at the grasp (the policy's approach ends ~5 cm off a block; with oracle plans this
    # expert solves 7 / 10 tuning seeds): the approach's recovery shown on purpose, as the detours did for the place.
    # Measured: 36 + 31 + 0 / 50 against visfz_mt2's 43 + 30 + 0, not bundled (docs/experiments/multitask.md)
    stages.append(frozen("visfz_mt2_sg", "1500", MULTITASK2, "visfz_mt2 on its demos and 384 shelf_placement demos "
                         "whose approaches are detoured", data=sg_demos, seed=9, from_export=True,
                         committed=MULTITASK2_REV))
    # the same data with the right wrist camera fed too: `small` reads the external and left wrist cameras, so the
    # right arm's approach is seen at ~2 px a block; its wrist camera shows the block at 8-20 px as it nears it
    # (the frozen encoder's tokens read the blocks to 3.5 cm from the external camera alone, 2.8 from all three).
    # Measured: 34 + 29 + 0 / 50 against visfz_mt2's 43 + 30 + 0, not bundled; 58 of 100 of the bundle's arms go for
    # another block than the expert's (docs/experiments/multitask.md)
    three = ModelSpec("small", decoder="block_ar", conditioning="ngm",
                      cameras=("external", "left_wrist", "right_wrist"))
    stages.append(frozen("visfz_mt2_rw", "1500", MULTITASK2, "visfz_mt2_sg's run with the right wrist camera fed "
                         "as well", data=sg_demos, seed=10, from_export=True, committed=MULTITASK2_REV,
                         model=three))
    # most failed arms go for another block than the expert's (the choice binds the instruction's, the
    # compartments' and the blocks' colours): the encoder trained with the policy instead of kept frozen, on
    # visfz_mt2_sg's data and schedule. Measured: 37 + 36 + 0 / 50 against 43 + 30 + 0, not bundled (73 is not
    # more than 73, and pepper_banana 6 below)
    stages.append(_train(
        "visfz_mt2_uv", "1500", "visfz_mt2_sg's run with the vision encoder trained too", data=sg_demos, seed=11,
        threads=2, init=InitSpec(parent=MULTITASK2, keep_stats=True, from_export=True, committed=MULTITASK2_REV),
        optim=Optimizer(lr=3e-4, warmup=20, **b16),
        augment=Augmentation(**noise, first_window_frac=0.5, self_feed_prob=1.0),
        readouts=ReadOuts(object_weight=3, object_first_block=True, **yaw)))
    # the plan read-out of the first block asks for the named blocks in the instruction's order; the approach needs
    # the block of each arm (the one whose compartment is on its side: instruction, compartments and blocks bound by
    # colour). visfz_mt2_sg's run, seed and data with the read-out's labels in the arms' order (objects.json's
    # arm_objects), nothing else changed. Rule fixed before it ran. Measured: 34 + 29 + 0 / 50, approaches 31 own of
    # 100, not bundled; the first block reads the blocks on its training layouts only (docs/experiments/multitask.md)
    stages.append(frozen("visfz_mt2_ao", "1500", MULTITASK2, "visfz_mt2_sg's run with the plan read-out learning "
                         "each arm's object", data=sg_demos, seed=9, from_export=True, committed=MULTITASK2_REV,
                         object_order="arm"))
    # the shelf planner memorized its 128 layouts: its first block reads the named blocks on them
    # (ridge probe 5.2 cm, blind 9.3) and not on new ones (10.4, blind 9.6), and that block picks each arm's block.
    # Demos cost an episode a layout; a reset plan (the scripted expert's plan from the reset, rendered as a demo's
    # first frames) ~0.4 s. visfz_mt2's run with 2,000 shelf layouts' first windows and 500 of each pepper task's
    # beside its demos (drawn as first windows are), nothing else changed. Rule fixed before it ran: bundled if the
    # tuning seeds' sum beats 73 with neither pepper task more than 4 below 43 / 30. Measured: 41 + 37 + 0 / 50,
    # bundled; shelf's arms still pick a block blind (docs/experiments/multitask.md)
    rp_data = replace(mt2_demos, plans=(PlanLayouts(("shelf_placement",), 2000),
                                        PlanLayouts(("pepper_banana", "pepper_swap"), 500)))
    stages.append(frozen(RESETPLANS, "1500", MULTITASK2, "visfz_mt2 on its demos and the first plans of 2,000 "
                         "shelf_placement and 500 of each pepper task's layouts", data=rp_data,
                         seed=12, from_export=True, committed=MULTITASK2_REV))
    # the bundle's first block reads the named blocks on new layouts (7.6 cm, blind 9.7) but not each arm's (9.5,
    # blind 9.7), on its trained layouts either (9.1): the read-out in the arms' order, on the 2,128 shelf layouts
    # now (it memorized 512 before, visfz_mt2_ao), from the bundle's export, its data, seed 13. Rule fixed before
    # it ran: bundled if the tuning seeds' sum beats 78 with neither pepper task more than 4 below 41 / 37.
    # Measured: 33 + 31 + 0 / 50, approaches 35 own of 100: not bundled (docs/experiments/multitask.md)
    stages.append(frozen("visfz_mt2_rp_ao", "1500", RESETPLANS, "visfz_mt2_rp on its data with the plan read-out "
                         "learning each arm's object", data=rp_data, seed=13, from_export=True,
                         committed=RESETPLANS_REV, object_order="arm"))
    # the bundle's encoder was trained when a shelf layout labelled only the instruction's two blocks (which an
    # image cannot tell from the distractor). Its frozen tokens carry the blocks (ridge on 1,200 layouts: 2.0 cm from
    # the external camera, blind 10.2; a fresh ViT trained with a read-out of all three: 1.6), but its first plan
    # block hardly (8.2 cm, blind 10.4; docs/experiments/multitask.md): the encoder retrained alone from the bundle's
    # on 4,000 layouts of each task labelled with every object, then the bundle's run on it, frozen. Rule fixed
    # before they ran: bundled if the tuning seeds' sum beats 78 with neither pepper task more than 4 below 41 / 37.
    # Measured: tokens 0.85 cm from the external camera; 43 + 24 + 0 / 50, the first block finds the named blocks
    # (3.2 cm on new layouts) and the arms still pick blind: not bundled (docs/experiments/multitask.md)
    stages.append(_train(
        "visfz_mt2_rv_vision", "3000", "the bundle's encoder alone on 4,000 labelled layouts of each task (all "
        "three blocks)", data=replace(mt2_demos, layouts=Layouts(TASKS, 4000)),
        init=InitSpec(parent=RESETPLANS, keep_stats=True, from_export=True, committed=RESETPLANS_REV),
        trainable=Trainable(vision_only=True), readouts=ReadOuts(object_vision_weight=1, object_frames=128, **yaw),
        optim=Optimizer(lr=1e-3, warmup=50, **b16), schedule=Schedule(val_every=500), seed=14, threads=2))
    stages.append(frozen("visfz_mt2_rv", "1500", "visfz_mt2_rv_vision", "visfz_mt2_rp's run on the retrained "
                         "encoder, frozen", data=rp_data, seed=14))
    # its first block finds the named blocks now but not which arm takes which (the compartments' order decides):
    # the read-out in the arms' order, as visfz_mt2_rp_ao tried when the blocks were not found yet, from its run,
    # its data, seed 15. Rule fixed before it ran: bundled if the tuning seeds' sum beats 78 with neither pepper task
    # more than 4 below 41 / 37. Measured: 38 + 32 + 1 / 50, 62 of 100 shelf arms go for their own block (36
    # before), each arm's block read 3.9 cm from the first block: not bundled (docs/experiments/multitask.md)
    stages.append(frozen("visfz_mt2_rv_ao", "1500", "visfz_mt2_rv", "visfz_mt2_rv on its data with the plan "
                         "read-out learning each arm's object", data=rp_data, seed=15, object_order="arm"))
    # the arms take their own blocks now; the grasp is what fails (27 of 100 lifted, closest TCP 4.5-5.5 cm; with
    # oracle plans this expert grasps 17 of 20): visfz_mt2_sg's approach detours (384 shelf demos) beside rp_data,
    # from visfz_mt2_rv_ao's run, seed 16. Rule fixed before it ran: bundled if the tuning seeds' sum beats 78 with
    # neither pepper task more than 4 below 41 / 37
    stages.append(frozen("visfz_mt2_rv_sg", "1500", "visfz_mt2_rv_ao", "visfz_mt2_rv_ao on its data and 384 "
                         "shelf_placement demos whose approaches are detoured",
                         data=replace(sg_demos, plans=rp_data.plans), seed=16, object_order="arm"))
    # measured: 42 + 19 + 1 / 50, shelf arms 72 own of 100, blocks lifted 35: pepper_swap lost 13 with its share of
    # the demos (57 -> 40 %). Not bundled. The mean of the two runs' weights (one lineage, one encoder), the same rule
    stages.append(Stage("visfz_mt2_rv_soup", average=("visfz_mt2_rv_ao", "visfz_mt2_rv_sg"),
                        why="the mean of visfz_mt2_rv_ao's weights (pepper_swap) and visfz_mt2_rv_sg's (the grasp)"))
    # measured: 44 + 25 + 1 / 50, blocks lifted 37 of 100: not bundled. pepper_swap is what stays short (its places
    # and releases): the mean's export on rp_data again (pepper_swap 57 % of the demos), 800 steps (what the session
    # had left, fixed before it ran), seed 17, the same rule. Measured: 39 + 30 + 2 / 50, both blocks grasped in 10
    # episodes of 50 (visfz_mt2_rv_ao: 2): not bundled (docs/experiments/multitask.md)
    stages.append(frozen("visfz_mt2_rv_soup_rp", "800", "visfz_mt2_rv_soup", "the mean's fp16 export on "
                         "visfz_mt2_rv_ao's data again", data=rp_data, seed=17, from_export=True, object_order="arm"))
    # every run since visfz_mt2_rv_ao trades pepper_swap (its share of the demos) against the shelf's grasp (its
    # approach detours), each 1,500 steps or less: one mix holding both, trained 3,000 steps as two stages of 1,500
    # (the 60-minute stage) from visfz_mt2_rv_soup_rp's run: rp_data, pepper_swap's 384 place-detoured demos
    # (visfz_mt2_dt: 41 / 50 pepper_swap), the shelf's 384 approach-detoured ones, and 128 more pepper_banana demos so
    # that its share stays at visfz_mt2_rv_sg's (~20 %). Rule fixed before they ran, on the second stage: bundled if
    # the tuning seeds' sum beats 78 with neither pepper task more than 4 below 41 / 37
    mix_data = replace(rp_data, demos=(Demos("pepper_banana", 384), Demos("pepper_swap", 512),
                                       Demos("shelf_placement", 128), Demos("pepper_swap", 384, 7000, DETOURS),
                                       Demos("shelf_placement", 384, 7000, DETOURS, "grasp")))
    stages.append(frozen("visfz_mt2_rv_mix", "1500", "visfz_mt2_rv_soup_rp", "visfz_mt2_rv_soup_rp on one mix of "
                         "both tasks' detours", data=mix_data, seed=18, object_order="arm"))
    # Measured: 40 + 36 + 3 / 50 on the tuning seeds, 79 against 78: bundled (evaluation seeds 39 + 37 + 2; the
    # first stage alone not evaluated; docs/experiments/multitask.md)
    stages.append(frozen(BUNDLE, "1500", "visfz_mt2_rv_mix", "visfz_mt2_rv_mix trained on, another "
                         "batch order", data=mix_data, seed=19, object_order="arm"))
    # every stage so far started its read-out heads new: their loss (x 3) is ~20 of a first step's ~23 (obj ~7
    # against ~0.03 trained) and leads the warm-up's updates into the backbone for ~50 steps. A third 1,500 steps on
    # the bundle's mix from its run, the heads kept (its train_state.pt), seed 20. Rule fixed before it ran: bundled
    # if the tuning seeds' sum beats 79 with neither pepper task more than 4 below 40 / 36. Measured: its first step's
    # obj 0.05 (the bundle's stages: 6.8-7.0); 39 + 27 + 5 / 50, shelf blocks lifted 45 of 100: not bundled
    # (pepper_swap's red pepper reached its plate 38 times of 50, the bundle's 50; docs/experiments/multitask.md)
    stages.append(frozen("visfz_mt2_rv_mix3", "1500", BUNDLE, f"{BUNDLE} trained on with its read-out heads, "
                         "another batch order", data=mix_data, seed=20, object_order="arm", heads_from_init=True))
    # the mean of the two last runs of one lineage (a tail average): the same rule, fixed before it ran. Measured:
    # 39 + 40 + 0 / 50 (pepper_swap's best tuning figure; shelf blocks lifted 41 of 100): 79 is not above 79, not
    # bundled (docs/experiments/multitask.md)
    stages.append(Stage("visfz_mt2_rv_mix_soup", average=(BUNDLE, "visfz_mt2_rv_mix3"),
                        why=f"the mean of {BUNDLE}'s weights and visfz_mt2_rv_mix3's"))
    # Table 4's variants: visfz_mt2_dtb is Block-AR + NGM; these two differ from it in the conditioning (the NGM
    # route left out, the expert trained on with its suffix alone) and the planner's decoder, nothing else (init,
    # data, seed, steps)
    stages += [
        frozen(f"visfz_mt2_dtb_{dec}_suffix", "1500", MULTITASK2, f"visfz_mt2_dtb's run as {dec} + suffix",
               data=dt2_demos, seed=8, from_export=True, committed=MULTITASK2_REV,
               model=ModelSpec("small", decoder=dec, conditioning="suffix"))
        for dec in ("block_ar", "token_ar")
    ]
    return tuple(stages)


MT_STEPS = 1200  # the multi-task policy stages' schedule, fixed before they ran (2.6 s a step on the 2 cores: ~52 min)


def _multitask() -> tuple[Stage, ...]:
    """The multi-task recipe from nothing: the ``small_conv`` encoder trained alone to find every object and goal
    of all three tasks on labelled layouts, then the three variants of the paper on 160 demos per task on that
    encoder, frozen (the variants share it). ``mt_block_ar_ngm`` is the one evaluated for the bundle."""
    conv = "small_conv"
    stages = [_train(
        "mt_vision", "800", "the 96 px conv encoder alone: every object and goal of the three tasks on layouts",
        data=DataSpec(demos=per_task(16), layouts=Layouts(TASKS, 1500)),
        model=ModelSpec(conv, decoder="block_ar", conditioning="ngm"), trainable=Trainable(vision_only=True),
        readouts=ReadOuts(object_vision_weight=1, object_yaw_weight=1, object_frames=64),
        optim=Optimizer(lr=1e-3, warmup=50, batch_planner=16, batch_expert=16),
        schedule=Schedule(val_every=250, val_batches=2), threads=2)]
    for dec, cond in (("block_ar", "ngm"), ("block_ar", "suffix"), ("token_ar", "suffix")):
        stages.append(_train(
            f"mt_{dec}_{cond}", str(MT_STEPS), "the policy on 160 demos per task on mt_vision's encoder, frozen",
            data=DataSpec(demos=per_task(160)), model=ModelSpec(conv, decoder=dec, conditioning=cond),
            # the suffix variants have no NGM route to load: they take mt_vision's encoder alone (for the NGM one
            # that is the same: vision_only never trains the rest of mt_vision, its seed-0 initialization)
            init=InitSpec(parent="mt_vision", encoder_only=cond != "ngm"), trainable=Trainable(freeze_vision=True),
            optim=Optimizer(lr=1e-3, warmup=50, batch_planner=16, batch_expert=16),
            augment=Augmentation(state_noise_prob=0.5, state_noise_bins=12, first_window_frac=0.5,
                                 self_feed_prob=0.5),
            readouts=ReadOuts(object_weight=3, object_first_block=True, object_yaw_weight=1),
            schedule=Schedule(save_every=100, val_every=500, val_batches=2), threads=2))
    return tuple(stages)


STAGES: dict[str, Stage] = {s.name: s for s in _bundle() + _multitask()}


def get_stage(name: str, registry: dict[str, Stage] | None = None) -> Stage:
    reg = STAGES if registry is None else registry
    if name not in reg:
        raise ConfigError(f"unknown stage {name!r}; the stages: {', '.join(reg)}")
    return reg[name]


def needed(name: str, registry: dict[str, Stage] | None = None) -> list[Stage]:
    """``name`` and every stage it needs, parents first (in registry order)."""
    reg = STAGES if registry is None else registry
    want: set[str] = set()

    def visit(n: str) -> None:
        if n not in want:
            want.add(n)
            for p in get_stage(n, reg).parents:
                visit(p)

    visit(name)
    return [s for s in reg.values() if s.name in want]


def chain(name: str, registry: dict[str, Stage] | None = None) -> list[Stage]:
    """The line of stages ``name`` descends from, root first (through an average's last input)."""
    out = [get_stage(name, registry)]
    while out[-1].parent:
        out.append(get_stage(out[-1].parent, registry))
    return out[::-1]


def history(name: str, registry: dict[str, Stage] | None = None) -> str:
    """The chain as one line: each stage's schedule, where it starts from an export, and its data where that
    changes ("block_ar_ngm 2200 on 128 demos per task of ... (seeds 100..227); block_ar_ngm_default 3000 on ...;
    visobj 900 2100 from block_ar_ngm_default's fp16 export; ...")."""
    items, last = [], None
    for s in chain(name, registry):
        if s.average:
            names = " and ".join(f"{a}'s" for a in s.average)
            items.append(f"{s.name}: the mean of {names} weights")
            continue
        text = f"{s.name} {s.schedule}"
        if s.config.init.from_export:
            text += f" from {s.config.init.parent}'s fp16 export"
        data = s.config.data
        if replace(data, root=None) != last:
            text += f" on {data.describe()}"
            last = replace(data, root=None)
        items.append(text)
    return "; ".join(items)


def demo_seeds(stage: Stage) -> str:
    """The demos the stage trains on, by rule."""
    d = stage.config.data if stage.config is not None else None
    return describe_demos(d.demos, d.takeovers) if d is not None else ""


def provenance(stage: Stage, registry: dict[str, Stage] | None = None) -> dict:
    """The metadata every checkpoint of ``stage`` carries, from the stage objects."""
    out = {"stage": stage.name, "parent": stage.parent, "schedule": stage.schedule,
           "recipe": "wayvla_core.training.recipes", "trained_from": history(stage.name, registry),
           "chain": [{"stage": s.name, "parent": s.parent, "schedule": s.schedule, **({"average": list(s.average)}
                      if s.average else {"from_export": s.config.init.from_export, "seed": s.config.seed,
                                         "data": s.config.data.describe()})} for s in chain(stage.name, registry)]}
    if stage.average:
        out["average_of"] = list(stage.average)
    elif stage.config.init.from_export:
        out["init_from"] = f"the fp16 export of {stage.parent}"
    return out


# --- shortened recipes (the tests' make policy) --------------------------------------------------------------
def scaled(stage: Stage, steps: float = 1.0, demos: float = 1.0) -> Stage:
    """The stage with every segment's steps and every rule's demo and layout counts scaled (rounded up, at least
    1): the whole recipe's structure in a run of seconds."""
    if stage.average or (steps == 1.0 and demos == 1.0):
        return stage

    def up(n: int, f: float) -> int:
        return max(1, math.ceil(n * f - 1e-9))

    segs = tuple(Segment(up(s.steps, steps), None if s.stop_at is None else up(s.stop_at, steps))
                 for s in stage.segments)
    d = stage.config.data
    data = replace(d, demos=tuple(replace(r, episodes=up(r.episodes, demos)) for r in d.demos),
                   takeovers=tuple(replace(r, seeds=up(r.seeds, demos)) for r in d.takeovers),
                   layouts=None if d.layouts is None else replace(d.layouts, count=up(d.layouts.count, demos)),
                   plans=tuple(replace(r, count=up(r.count, demos)) for r in d.plans))
    cfg = replace(stage.config, data=data).with_(**{"schedule.steps": segs[-1].steps,
                                                    "schedule.stop_at": segs[-1].stop_at})
    return replace(stage, config=cfg, segments=segs)
