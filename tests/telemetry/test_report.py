"""The telemetry report on synthetic bags with known timings returns exactly those latencies, duty
cycles and counts, grouped by decoder; the CLI prints the table, JSON and a timeline PNG; paths that
are not bags, or truncated bags, give a clear error."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import matplotlib.image as mpimg
import pytest

from tests.telemetry.synthetic_bags import Req, write_episode
from wayvla_telemetry.bagfile import BagError
from wayvla_telemetry.cli import main as cli
from wayvla_telemetry.report import load_episode, report

BLOCK = [Req(), Req(ends_plan=True), Req(rejected=True), Req(hold_ticks=5, plan_ms=131.5, expert_ms=170.0),
         Req(injected_ms=50.0, plan_leg_ms=2.0, request_leg_ms=1.0, queue_ms=0.0, motion_ticks=10)]
TOKEN = [Req(plan_ms=1094.0, passes=120, motion_ticks=15, segment_expert_ms=(162.0, 158.0)) for _ in range(3)]


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> dict:
    d = tmp_path_factory.mktemp("bags")
    return {"block": (d / "block", write_episode(d / "block", BLOCK, "block_ar")),
            "block2": (d / "block2", write_episode(d / "block2", BLOCK[:2], "block_ar", storage="sqlite3")),
            "token": (d / "token", write_episode(d / "token", TOKEN, "token_ar", extra_topics=True))}


def test_per_request_figures_are_the_known_timings(bags: dict) -> None:
    path, exp = bags["block"]
    ep = load_episode(path)
    assert ep.decoder == "block_ar" and len(ep.requests) == 5
    assert [r.plan_ms for r in ep.requests] == pytest.approx(exp["plan_ms"], abs=1e-6)
    assert [r.transport_ms for r in ep.requests] == pytest.approx(exp["transport_ms"], abs=1e-6)
    answered = [r for r in ep.requests if r.round_trip_ms is not None]
    assert [r.round_trip_ms for r in answered] == pytest.approx(exp["round_trip_ms"], abs=1e-6)
    assert ep.requests[2].rejected and ep.requests[2].round_trip_ms is None  # never executed
    assert [r.planner_ms for r in ep.requests] == pytest.approx(exp["planner_ms"], abs=1e-6)
    assert ep.requests[4].planner_ms == pytest.approx(1.0 + 125.0 + 50.0)  # injected latency is planner time
    assert [r.request_wait_ms for r in ep.requests] == pytest.approx([3.0, 3.0, 3.0, 3.0, 1.0], abs=1e-6)
    assert [r.motion_ns / 1e6 for r in answered] == pytest.approx(exp["motion_ms"], abs=1e-6)
    assert ep.segment_expert_ms == pytest.approx(exp["segment_expert_ms"])
    assert ep.duty == pytest.approx(exp["duty"], rel=1e-9)
    assert (ep.rejected, ep.holds) == (exp["rejected"], exp["holds"]) == (1, 1)
    # round trip = planner + transport + expert wait, request by request
    for r in answered:
        assert r.round_trip_ms == pytest.approx(r.transport_ms + r.planner_ms + r.expert_wait_ms, abs=1e-6)


def test_summary_groups_by_decoder_and_averages_duty_over_episodes(bags: dict) -> None:
    (b1, e1), (b2, e2), (t, et) = bags["block"], bags["block2"], bags["token"]
    s = report([b1, t, b2])["summary"]
    assert set(s) == {"block_ar", "token_ar"}
    blk, tok = s["block_ar"], s["token_ar"]
    assert (blk["episodes"], blk["requests"], tok["episodes"], tok["requests"]) == (2, 7, 1, 3)
    assert blk["plan_ms"] == pytest.approx(sum(e1["plan_ms"] + e2["plan_ms"]) / 7)
    rts = e1["round_trip_ms"] + e2["round_trip_ms"]
    assert blk["round_trip_ms"] == pytest.approx(sum(rts) / len(rts))
    c = blk["complete"]  # the Fig. 4(b) parts add up to the round trip
    assert c["planner_ms"] + c["transport_ms"] + c["expert_wait_ms"] == pytest.approx(blk["round_trip_ms"])
    assert blk["duty_pct"] == pytest.approx(100 * (e1["duty"] + e2["duty"]) / 2)  # per episode, then averaged
    assert tok["duty_pct"] == pytest.approx(100 * et["duty"])
    assert tok["expert_ms"] == pytest.approx(160.0) and tok["plan_ms"] == pytest.approx(1094.0)
    assert (tok["passes_mean"], tok["passes_max"], blk["passes_max"]) == (120, 120, 8)
    assert (blk["end_markers"], blk["plans"], tok["end_markers"]) == (2, 7, 0)
    assert (blk["rejected"], blk["holds"], tok["rejected"]) == (1, 1, 0)


def test_cli_report_json_text_and_raw_topic_note(bags: dict, capsys: pytest.CaptureFixture) -> None:
    (b, _), (t, et) = bags["block"], bags["token"]
    assert cli(["report", str(b), str(t), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["summary"]["token_ar"]["duty_pct"] == pytest.approx(100 * et["duty"])
    assert rep["episodes"][1]["raw_topics"] == ["/mystery"]
    assert cli(["report", str(t)]) == 0
    out = capsys.readouterr().out
    assert "recorded raw (no decodable definition): /mystery" in out
    assert "Duty %" in out and "token_ar" in out and "1094.0" in out


def test_timeline_png(bags: dict, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "fig" / "timeline.png"
    assert cli(["timeline", str(bags["block"][0]), str(bags["token"][0]), "--out", str(out)]) == 0
    img = mpimg.imread(out)
    assert img.shape[0] > 400 and img.shape[1] > 1000
    assert (img[..., :3] < 0.9).mean() > 0.05  # something is drawn, not a blank canvas


def test_not_a_bag_and_truncated_bags_give_clear_errors(bags: dict, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "file.txt").write_text("hello")
    cases = {tmp_path / "missing": "no such file", tmp_path / "empty": "not a rosbag2 bag",
             tmp_path / "file.txt": "is a file"}
    # recorder killed (SIGKILL) before closing: the split still in its scratch directory, no metadata.yaml
    killed = tmp_path / "killed"
    (killed / "killed_0").mkdir(parents=True)
    src = next(bags["block"][0].glob("*.mcap"))
    (killed / "killed_0" / "killed_0.mcap").write_bytes(src.read_bytes()[:4096])
    cases[killed] = "truncated bag"
    # storage file cut short after the metadata was written
    cut = tmp_path / "cut"
    shutil.copytree(bags["block"][0], cut)
    f = next(cut.glob("*.mcap"))
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    cases[cut] = "truncated"
    # a bag without executor telemetry
    other = tmp_path / "other"
    write_episode(other, [], "block_ar")
    cases[other] = "no executor telemetry"
    for path, words in cases.items():
        with pytest.raises(BagError, match=words):
            load_episode(path)
        assert cli(["report", str(path)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("wayvla-telemetry: error: ") and str(path) in err and "Traceback" not in err
