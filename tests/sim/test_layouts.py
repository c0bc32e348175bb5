"""`wayvla-sim-layouts`: one labelled frame per layout, with the pixels a demo of the same seed gives training
(render, JPEG, decode, resize) and the labels its objects.json holds; bad arguments are refused."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from wayvla_core.data.dataset import decode_resize, object_labels
from wayvla_core.data.layouts import load_layouts

ROOT = Path(__file__).resolve().parents[2]
BIN = ROOT / "install" / "wayvla_sim" / "bin"


def cli(name: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / name), *args], env=dict(os.environ), capture_output=True, text=True,
                          timeout=240)


def first_external_frame(bag: Path) -> bytes:
    ts = get_typestore(Stores.ROS2_JAZZY)
    with Reader(bag) as r:
        conns = [c for c in r.connections if c.topic == "/camera/external/image_raw/compressed"]
        for conn, _, raw in r.messages(connections=conns):
            return bytes(ts.deserialize_cdr(raw, conn.msgtype).data)
    raise AssertionError(f"{bag} has no external frame")


def test_layouts_match_the_demos_first_frame_and_objects(tmp_path: Path) -> None:
    out = tmp_path / "layouts.npz"
    r = cli("wayvla-sim-layouts", "--task", "pepper_banana", "pepper_swap", "--count", "2", "--seed-start", "3",
            "--image-size", "48", "--size", "16", "--out", str(out))
    assert r.returncode == 0, r.stderr[-3000:]
    f = load_layouts(out)
    assert f["images"].shape == (4, 16, 16, 3) and f["tasks"].tolist() == ["pepper_banana"] * 2 + ["pepper_swap"] * 2
    assert f["seeds"].tolist() == [3, 4, 3, 4]
    assert len({im.tobytes() for im in f["images"]}) == 4  # four layouts, four pictures
    demos = tmp_path / "demos"
    r = cli("wayvla-sim-demos", "--task", "pepper_banana", "--episodes", "1", "--seed-start", "4", "--out",
            str(demos), "--image-size", "48", "--camera-rate", "5")
    assert r.returncode == 0, r.stderr[-3000:]
    bag = demos / "pepper_banana_0004"
    assert np.array_equal(f["images"][1], decode_resize(first_external_frame(bag), (16, 16)))
    demo_labels = object_labels(json.loads((bag / "objects.json").read_text()))
    layout_labels = object_labels(json.loads(str(f["objects"][1])))
    # the targets as the demo's objects.json has them, then the goals (the two boxes: a position, no yaw)
    assert all(np.array_equal(a[:2], b[:2]) for a, b in zip(demo_labels, layout_labels, strict=True))
    assert layout_labels[1][:5].tolist() == [[True, False], [True, True], [True, False], [True, False],
                                             [False, False]]


def test_shelf_layouts_label_every_block_and_compartment_by_colour() -> None:
    """The instruction picks two of three blocks and the seed shuffles the compartments: the vision read-out's
    labels are every block and every compartment in colour order, whatever the instruction says."""
    from wayvla_sim.demos import scene_layout
    from wayvla_sim.sim import DualArmSim

    sim = DualArmSim(image_size=32, cameras=("external",))
    cells = set()
    for seed in range(6):
        sim.reset("shelf_placement", seed)
        lay = scene_layout(sim)
        names = list(lay["initial_positions_m"])
        assert names == ["red_block", "green_block", "blue_block", "red_cell", "green_cell", "blue_cell"]
        for c in ("red", "green", "blue"):
            assert np.allclose(lay["initial_positions_m"][f"{c}_block"], sim.data.body(f"{c}_block").xpos)
            assert np.allclose(lay["initial_positions_m"][f"{c}_cell"][:2], sim.task.layout["cells"][c])
        cells.add(round(lay["initial_positions_m"]["red_cell"][1], 2))
        labels, valid = object_labels(lay)
        assert valid[:, 0].all() and valid[:3, 1].all() and not valid[3:, 1].any()  # cubes' yaws; cells none
    assert len(cells) > 1  # the red compartment moves with the seed


def test_cli_refuses_eval_seeds_an_existing_file_and_bad_sizes(tmp_path: Path) -> None:
    from wayvla_sim.layouts import main

    out = tmp_path / "l.npz"
    assert main(["--task", "pepper_banana", "--count", "5", "--seed-start", "998", "--out", str(out)]) == 2
    assert main(["--task", "nope", "--count", "1", "--seed-start", "0", "--out", str(out)]) == 2
    assert main(["--task", "pepper_banana", "--count", "1", "--seed-start", "0", "--out", str(tmp_path / "l.npy")]) == 2
    assert main(["--task", "pepper_banana", "--count", "1", "--seed-start", "0", "--out", str(out), "--size", "64",
                 "--image-size", "48"]) == 2
    out.write_bytes(b"not a layouts file")
    assert main(["--task", "pepper_banana", "--count", "1", "--seed-start", "0", "--out", str(out)]) == 2
    with pytest.raises(ValueError, match="not a wayvla-sim-layouts file"):
        load_layouts(out)
    assert not list(tmp_path.glob("*.partial.npz"))


def test_reset_plans_are_the_first_window_of_a_demo_of_that_seed(tmp_path: Path) -> None:
    """`--plans`: a layout's entry is, example for example, the first planner window training reads from a demo of
    the same seed (cameras, instruction, state block, the plan's target blocks, object labels in both orders), so
    that the extra first windows teach what the demos do, on more layouts."""
    from wayvla_core.data.dataset import DemoDataset, ResetPlans
    from wayvla_core.data.layouts import load_plans

    out, demos = tmp_path / "plans.npz", tmp_path / "demos"
    r = cli("wayvla-sim-layouts", "--task", "shelf_placement", "pepper_banana", "--count", "3", "--seed-start", "3",
            "--image-size", "48", "--size", "16", "--plans", "--cameras", "external", "left_wrist", "--workers", "2",
            "--out", str(out))
    assert r.returncode == 0, r.stderr[-3000:]
    f = load_plans(out)
    assert f["tasks"].tolist() == ["shelf_placement"] * 3 + ["pepper_banana"] * 3  # the tasks' order, then seeds
    assert f["seeds"].tolist() == [3, 4, 5] * 2 and f["plan_images"].shape == (6, 2, 16, 16, 3)
    assert np.array_equal(f["images"], f["plan_images"][:, 0])  # the first camera is the external one here
    r = cli("wayvla-sim-demos", "--task", "shelf_placement", "--episodes", "1", "--seed-start", "4", "--out",
            str(demos), "--image-size", "48", "--camera-rate", "5")
    assert r.returncode == 0, r.stderr[-3000:]
    for order in ("task", "arm"):
        ds = DemoDataset(demos, image_size=16, cameras=("external", "left_wrist"), progress=False,
                         object_order=order)
        plans = ResetPlans([out], ds, object_order=order)
        demo, plan = ds[0], plans[1]  # the demo's first window; the plans' shelf_placement seed 4
        assert demo["step"] == 0 and plan["episode"] == "plans:shelf_placement_0004"
        for key in ("images", "state_ids", "target_ids", "target_mask", "input_ids", "objects", "objects_valid"):
            assert np.array_equal(demo[key], plan[key]), key
        assert demo["instruction"] == plan["instruction"] and demo["ends"] == plan["ends"]
        assert np.allclose(demo["state"], plan["state"])
    assert not np.array_equal(plans[0]["target_ids"], plans[1]["target_ids"])  # another layout, another plan
    wrong = DemoDataset(demos, image_size=16, cameras=("external",), progress=False)
    with pytest.raises(ValueError, match="--plans --cameras external --size 16"):
        ResetPlans([out], wrong)
    with pytest.raises(ValueError, match="not a `wayvla-sim-layouts --plans` file"):
        load_plans(tmp_path / "missing.npz")
