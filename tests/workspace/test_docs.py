"""The README and docs name only things that exist: every repository path, every command (console scripts, make
targets, bringup and bench scripts, `ros2 run PACKAGE EXECUTABLE`), every `--flag` of those commands and every
`-p name:=` node parameter. A renamed flag or a moved file fails here instead of in a user's terminal."""

from __future__ import annotations

import functools
import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
DOCS = [README, *sorted((ROOT / "docs").glob("*.md"))]
HISTORY = sorted((ROOT / "docs" / "experiments").glob("*.md"))  # paths must exist; old flags may be told of
TOP = ("wayvla_[a-z_]+", "bringup_scripts", "bench", "tests", "docs", "CONVENTIONS\\.md", "CHANGES\\.md", "Makefile",
       "constraints\\.txt", "requirements\\.txt")
PATH_RE = re.compile(rf"(?<![\w/.~-])(?:{'|'.join(TOP)})(?:/[\w.\-]+)*/?")
ROS_PARAMS = ("use_sim_time",)  # declared by rclpy itself
FENCE_RE = re.compile(r"```(?:bash|sh|console)?\n(.*?)```", re.S)
INLINE_RE = re.compile(r"`([^`\n]+)`")


def code_lines(doc: Path) -> list[str]:
    """Shell lines of fenced blocks (continuations joined, comments dropped) and inline code spans."""
    text = doc.read_text()
    lines = []
    for block in FENCE_RE.findall(text):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split("  #")[0].split(" # ")[0].strip()
            if line and not line.startswith("#"):
                lines.append(line)
    lines += [m.strip() for m in INLINE_RE.findall(FENCE_RE.sub("", text))]
    return lines


@functools.cache
def executables() -> dict[str, Path]:
    found = {}
    for d in [*(ROOT / "install").glob("*/bin"), *(p for p in (ROOT / "install").glob("*/lib/*") if p.is_dir())]:
        for f in d.iterdir():
            if f.is_file() and f.stat().st_mode & 0o111:
                found.setdefault(f.name, f)
    return found


@functools.cache
def package_source(executable: str) -> str:
    """The sources of the package that installs ``executable`` (its argparse flags are spelled there)."""
    pkg = executables()[executable].relative_to(ROOT / "install").parts[0]
    return "\n".join(f.read_text() for f in (ROOT / pkg / pkg).rglob("*.py"))


@functools.cache
def node_params() -> str:
    return "\n".join(f.read_text() for p in ("wayvla_ros", "wayvla_planner_node", "wayvla_executor_node",
                                             "wayvla_sim_bridge", "wayvla_telemetry", "wayvla_bringup")
                     for f in (ROOT / p / p).rglob("*.py"))


def make_targets() -> set[str]:
    return set(re.findall(r"^([a-z][\w-]*):", (ROOT / "Makefile").read_text(), re.M))


def check_command(line: str) -> list[str]:
    """What in one command line does not exist (empty when everything does)."""
    try:
        words = shlex.split(line)
    except ValueError:
        return []
    while words and ("=" in words[0] and not words[0].startswith("-")):  # VAR=value prefixes
        words = words[1:]
    if not words:
        return []
    head, errors = words[0], []
    flags = [w.split("=")[0] for w in words[1:] if re.fullmatch(r"--[a-z][\w-]*(=.*)?", w)]
    params = [w.split(":=")[0] for i, w in enumerate(words) if ":=" in w and i
              and words[i - 1] in ("-p", "--sim-param", "--planner-param", "--executor-param")]
    if head == "make":
        errors += [f"make target {t!r}" for t in words[1:2] if "=" not in t and t not in make_targets()]
    elif head == "ros2" and words[1:2] == ["run"]:
        pkg, exe = (words[2:4] + ["", ""])[:2]
        if pkg and not (ROOT / "install" / pkg / "lib" / pkg / exe).is_file():
            errors.append(f"ros2 run {pkg} {exe}")
    elif head.startswith(("bringup_scripts/", "bench/")) or (head == "python" and words[1:2]
                                                                and words[1].startswith("bench/")):
        script = ROOT / (words[1] if head == "python" else head)
        if not script.exists():
            errors.append(f"script {script.relative_to(ROOT)}")
        elif script.is_file():  # a bringup script passes flags on to the scripts it runs
            src = script.read_text() if script.parent.name == "bench" else \
                "\n".join(f.read_text() for f in (ROOT / "bringup_scripts").iterdir() if f.is_file())
            errors += [f"{script.name} {f}" for f in flags if f not in src]
    elif head in executables() and (head.startswith("wayvla-") or head in ("player", "recorder")):
        src = package_source(head)
        errors += [f"{head} {f}" for f in flags if f != "--help" and f'"{f}"' not in src]
    elif head.startswith("wayvla-"):
        errors.append(f"command {head}")
    errors += [f"node parameter {p}" for p in params
               if p not in ROS_PARAMS and f'"{p.split(":")[-1]}"' not in node_params()]
    return errors


def test_readme_is_short() -> None:
    assert len(README.read_text().splitlines()) <= 200


@pytest.mark.parametrize("doc", DOCS + HISTORY, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_path_named_exists(doc: Path) -> None:
    text = doc.read_text()
    missing = sorted({m.rstrip(".,:;)/") for span in INLINE_RE.findall(text) + FENCE_RE.findall(text)
                      for m in PATH_RE.findall(span) if not (ROOT / m.rstrip(".,:;)")).exists()})
    assert not missing, f"{doc.relative_to(ROOT)} names paths that do not exist: {missing}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_command_flag_and_parameter_named_exists(doc: Path) -> None:
    errors = sorted({e for line in code_lines(doc) for e in check_command(line)})
    assert not errors, f"{doc.relative_to(ROOT)} names what does not exist: {errors}"
