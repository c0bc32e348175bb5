"""`wayvla-average`: the element-wise mean of the weights of checkpoints fine-tuned from one another (a "uniform
model soup", Wortsman et al. 2022; the runs must share their model, normalization and tokenizer).

    wayvla-average --out runs/policy/visfz_pb_avg runs/policy/visfz_pb runs/policy/visfz_pb2

Two stages of the same fine-tuning end in one basin, and their mean sits nearer its middle than either end; whether
that shows in closed loop is measured, not assumed (README, "Trained policies": the bundled mean against
`visfz_pb` on tuning and eval seeds). The mean is taken in fp32 whatever the inputs' dtype; ``--fp16`` writes it
as fp16.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from wayvla_core.checkpoint import CheckpointError, default_metadata, load_checkpoint, read_config, save_checkpoint

# The config.json sections that must agree: the same network, and the same meaning of its inputs and outputs.
SHARED = ("model", "profile", "norm_stats", "sigma_delta", "tokenizer", "training")


def average_state_dicts(sds: list[dict[str, torch.Tensor]], names: list[str]) -> dict[str, torch.Tensor]:
    """The element-wise fp32 mean of floating tensors (returned in the first's dtype); other tensors (counters,
    masks) must be equal in all."""
    keys = set(sds[0])
    for sd, name in zip(sds[1:], names[1:], strict=True):
        if set(sd) != keys:
            diff = sorted(keys ^ set(sd))
            raise CheckpointError(f"{name} and {names[0]} hold different weights, e.g. {diff[:3]}")
    out = {}
    for k, v in sds[0].items():
        if any(tuple(sd[k].shape) != tuple(v.shape) for sd in sds):
            raise CheckpointError(f"key {k!r} has shapes {[tuple(sd[k].shape) for sd in sds]} in {names}")
        if v.is_floating_point():
            out[k] = (sum(sd[k].float() for sd in sds) / len(sds)).to(v.dtype)
        elif all(torch.equal(sd[k], v) for sd in sds):
            out[k] = v
        else:
            raise CheckpointError(f"non-float key {k!r} differs between {names}; these runs cannot be averaged")
    return out


def average_checkpoints(sources: list[Path], out: Path, fp16: bool = False, metadata: dict | None = None) -> Path:
    """The mean of ``sources`` written to ``out``; ``metadata``: more to record (a recipe stage's provenance)."""
    if len(sources) < 2:
        raise ValueError(f"averaging needs at least two checkpoints, got {len(sources)}")
    if any(Path(s).resolve() == Path(out).resolve() for s in sources):
        raise ValueError(f"--out {out} is one of the inputs; write the average elsewhere")
    configs = [read_config(s) for s in sources]
    for s, cfg in zip(sources[1:], configs[1:], strict=True):
        for key in SHARED:
            if cfg.get(key) != configs[0].get(key):
                raise CheckpointError(f"{s} and {sources[0]} differ in config.json's {key!r}; only runs of one "
                                      "model on one normalization (fine-tuned from one another) can be averaged")
    models = [load_checkpoint(s) for s in sources]
    names = [str(s) for s in sources]
    weights = average_state_dicts([m.state_dict() for m in models], names)
    # The last input's training switches (decoder, conditioning, data...) describe the mean too; its command,
    # revision and time are this one's. Each input's metadata is kept below (its step and losses with it), the
    # episode lists (hundreds of names) only where they differ from the last input's.
    meta = {k: v for k, v in models[-1].checkpoint_metadata.items() if k not in ("step", "train", "validation")}
    lists = ("episodes", "val_episodes")
    inputs = [{"checkpoint": n, **{k: v for k, v in m.checkpoint_metadata.items()
                                   if k not in lists or v != meta.get(k)}} for n, m in zip(names, models, strict=True)]
    meta.update(default_metadata(averaged_from=inputs, **(metadata or {})))
    return save_checkpoint(out, models[0], fp16=fp16, metadata=meta, state_dict=weights)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="wayvla-average", description=__doc__.split("\n")[0])
    ap.add_argument("checkpoints", nargs="+", type=Path, help="two or more checkpoint directories")
    ap.add_argument("--out", type=Path, required=True, help="the averaged checkpoint's directory")
    ap.add_argument("--fp16", action="store_true", help="write fp16 weights (the bundled format)")
    a = ap.parse_args(argv)
    try:
        path = average_checkpoints(a.checkpoints, a.out, a.fp16)
    except (CheckpointError, FileNotFoundError, ValueError) as e:
        print(f"wayvla-average: error: {e}", file=sys.stderr)
        return 2
    print(f"wayvla-average: the mean of {len(a.checkpoints)} checkpoints written to {path}"
          f" ({'fp16' if a.fp16 else 'fp32'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
