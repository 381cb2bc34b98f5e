"""The tables of experiments/latent-motion/README.md, written from the committed run files.

    .venv/bin/python experiments/latent-motion/table.py            # rewrite table.md
    .venv/bin/python experiments/latent-motion/table.py --check    # exit 1 when table.md is stale

The LAM table: a folder here per run, holding lam_quality.json and config.yaml (its data and LAM
settings), in the order and with the labels of RUNS. The conditioning table: conditioning/*.json,
written by oracle_fdm.py, in the order of SCREENS.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import yaml

HERE = Path(__file__).resolve().parent
RUNS = {  # folder (relative to this one): the LAM, its video and what differs from the VQ defaults
    "rgb-expert": "RGB-only, VQ, expert video (the cpu preset before)",
    "rgb-play-changed": "RGB-only, VQ, play video, changed_weight 20",
    "rgb-expert-fsq": "RGB-only, FSQ, expert video",
    "rgb-play-fsq": "RGB-only, FSQ, play video",
    "rgb-play-fsq-changed": "RGB-only, FSQ, play video, changed_weight 20 (the cpu preset now)",
    "rgb-play-fsq-changed-3000": "the same, 3,000 steps",
    "../../docs/results/pipeline-cpu-fsq/lam-rgb": "RGB-only, `make demo` (the cpu preset now)",
    "../../docs/results/pipeline-cpu-fsq/lam-unilact": "UniLARN, `make demo` (the cpu preset now)",
}
SCREENS = {  # conditioning/<name>.json: what the decoder's latent tokens are
    "actions": "the true actions (a linear map of a_t..a_t+H-1)",
    "idm": "the IDM's continuous z~, no quantiser",
    "idm-stacked": "the same, the IDM reading the channel-stacked pair",
    "vq-nodiv": "IDM + VQ (cpu preset settings, no diversity loss)",
    "vq-batchnorm-nodiv": "IDM + batch standardisation + VQ (no diversity loss)",
    "fsq": "IDM + FSQ (8 x 4 x 4)",
    "fsq-batchnorm": "IDM + batch standardisation + FSQ (8 x 4 x 4)",
}
GOAL_CONTROL, GOAL_SEEN, GOAL_VIDEO = 1.5, 0.6, 0.4  # the targets the table is read against


def _f(x, digits=3) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def row(name: str, label: str) -> list[str] | None:
    path = HERE / name / "lam_quality.json"
    if not path.is_file():
        return None
    q = json.loads(path.read_text())
    cfg = yaml.safe_load((HERE / name / "config.yaml").read_text())
    control = {m: q["mse_changed_other_latent"][m] / q["mse_changed"][m] for m in q["mse_changed"]}
    sens = {m: v["ratio"] for m, v in q["fdm_sensitivity"].items()}
    probe = q["probe"].get("unified") or q["probe"].get("rgb") or {}  # the codes stage 2 predicts
    book = "unified" if "unified" in q["code_spread"] else "rgb"
    return [
        f"[{label}]({name}/lam_report.md)",
        str(cfg["lam_train"]["steps"]),
        " / ".join(f"{m} {_f(v, 2)}" for m, v in control.items()),
        " / ".join(f"{m} {_f(v, 3)}" for m, v in sens.items()),
        f"{q['usage'][book]['active']} / {_f(q['usage'][book]['perplexity'], 1)} / {_f(q['code_spread'][book]['spread'], 2)}",
        _f(probe.get("r2")),
        " / ".join(_f(v, 2) for v in probe["r2_dims"]) if "r2_dims" in probe else "–",
        _f(probe.get("r2_seen")),
        _f(probe.get("r2_video_only")),
    ]


def screen_table() -> str:
    steps = sorted(
        {
            e["step"]
            for name in SCREENS
            if (HERE / "conditioning" / f"{name}.json").is_file()
            for e in json.loads((HERE / "conditioning" / f"{name}.json").read_text())["evals"]
        }
    )
    head = ["decoder conditioned on", *(f"step {s}" for s in steps), "changed-pixel MSE, last step (copy o_t)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, label in SCREENS.items():
        path = HERE / "conditioning" / f"{name}.json"
        if not path.is_file():
            continue
        r = json.loads(path.read_text())
        at = {e["step"]: e for e in r["evals"]}
        last = r["evals"][-1]
        cells = [_f(at[s]["control_ratio"], 2) if s in at else "–" for s in steps]
        lines.append(
            f"| [{label}](conditioning/{name}.json) | "
            + " | ".join(cells)
            + f" | {_f(last['own'], 4)} ({_f(last['copy'], 4)}) |"
        )
    return "\n".join(lines) + "\n"


def dims_table() -> str:
    """Per-dimension probe R² (probe_dims.py) of every run in RUNS that has a probe_dims.json."""
    head = [
        "run",
        "codes",
        "action, all: x / y / z / gripper",
        "hand displacement, all: x / y / z / gripper",
        "displacement, fit on seen: seen",
        "displacement, fit on seen: video-only",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    dims = lambda v: " / ".join(_f(x, 2) for x in v) if v else "–"  # noqa: E731
    for name, label in RUNS.items():
        path = HERE / name / "probe_dims.json"
        if path.is_file():
            r = json.loads(path.read_text())
            d = r["displacement"]
            lines.append(
                f"| [{label}]({name}/probe_dims.json) | {r['code']} | {dims(r['action']['all'])} | "
                f"{dims(d['all'])} | {dims(d['seen'])} | {dims(d['video_only'])} |"
            )
    return "\n".join(lines) + "\n"


def table() -> str:
    head = [
        "run",
        "steps",
        "changed pixels: another pair's / own (goal ≥ 1.5)",
        "decoder sensitivity",
        "codes in use / perplexity / spread",
        "probe R² all",
        "R² x / y / z / gripper",
        "R² seen (goal ≥ 0.6)",
        "R² video-only (goal ≥ 0.4)",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, label in RUNS.items():
        cells = row(name, label)
        if cells:
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 when table.md differs from the runs' files")
    args = ap.parse_args()
    text = (
        "## The decoder's conditioning (changed pixels: another pair's / own)\n\n"
        + screen_table()
        + "\n## LAMs\n\n"
        + table()
        + "\n## The probe per dimension (probe_dims.py)\n\n"
        + dims_table()
    )
    out = HERE / "table.md"
    if args.check:
        if not out.is_file() or out.read_text() != text:
            print(f"{out}: stale; run {Path(__file__).name}", file=sys.stderr)
            return 1
        return 0
    out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
