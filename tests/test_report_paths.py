"""Reports name a run and its dataset by their folder, never by this machine's absolute path."""

import json

from unilact.eval.calvin import write_results_md
from unilact.eval.policy_report import write_policy_report


def test_policy_report_prints_names_not_absolute_paths(tmp_path):
    run = tmp_path / "runs" / "finetune-unilact"
    run.mkdir(parents=True)
    (run / "metrics.jsonl").write_text(json.dumps({"step": 1, "train/loss": 1.0}) + "\n")
    meta = {"step": 1, "dataset": str(tmp_path / "data" / "mt10"), "train_episodes": [0, 1], "val_episodes": [2]}
    text = write_policy_report(run, "Stage 3", meta).read_text()
    assert "Run `finetune-unilact`, step 1; dataset `mt10`; 2 training / 1 held-out episodes." in text
    assert str(tmp_path) not in text


def test_calvin_results_print_the_dataset_name(tmp_path):
    res = {
        "num_chains": 2,
        "results": [1, 2],
        "chain_sr": {i: 0.5 for i in range(1, 6)},
        "seed": 1,
        "execute": None,
        "dataset": str(tmp_path / "task_ABC_D"),
        "label": "x",
        "ep_len": 360,
        "avg_seq_len": 1.5,
        "task_info": {"open_drawer": {"success": 1, "total": 2}},
    }
    text = write_results_md(tmp_path, res).read_text()
    assert "Dataset `task_ABC_D`, label `x`" in text and str(tmp_path) not in text
