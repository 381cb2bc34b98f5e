"""The pipeline runner: stages skipped once done, an interrupted run resumes at the stage it was in."""

import json

import pytest

from unilact.config import load_config
from unilact.errors import ConfigError
from unilact.pipeline import Pipeline, build_pipeline


def make(out, calls, fail_at=None, cfg=None):
    p = Pipeline(out, cfg or load_config("smoke"), progress=False)
    for name in ("a", "b", "c"):
        def fn(n=name):
            if n == fail_at:
                raise KeyboardInterrupt  # as if Ctrl-C'd inside the stage
            calls.append(n)
        p.add(name, fn)
    return p


def test_interrupted_pipeline_resumes_at_the_interrupted_stage(tmp_path, capsys):
    calls = []
    with pytest.raises(KeyboardInterrupt):
        make(tmp_path, calls, fail_at="b").run()
    assert calls == ["a"]
    status = json.loads((tmp_path / "pipeline.json").read_text())
    assert status["stages"]["a"]["state"] == "done" and status["stages"]["b"]["state"] == "running"
    make(tmp_path, calls).run()
    assert calls == ["a", "b", "c"]  # a was not run again
    out = capsys.readouterr().out
    assert "[1/3] a: done earlier, skipped" in out
    make(tmp_path, calls).run()
    assert calls == ["a", "b", "c"]


def test_pipeline_refuses_a_directory_with_other_settings(tmp_path):
    make(tmp_path, []).run()
    with pytest.raises(ConfigError, match="other settings"):
        make(tmp_path, [], cfg=load_config("smoke", ["eval.episodes=3"])).run()


def test_default_pipeline_has_every_stage_and_the_baselines(tmp_path):
    names = [n for n, _ in build_pipeline(tmp_path, load_config("cpu"), progress=False).stages]
    assert names[0] == "collect" and names[-1] == "report"
    for variant in ("unilact", "rgb"):
        assert [f"train-lam-{variant}", f"label-{variant}", f"pretrain-{variant}", f"finetune-{variant}",
                f"eval-{variant}"] == [n for n in names if n.endswith(f"-{variant}")]  # fmt: skip
    assert names[-3:-1] == ["finetune-none", "eval-none"]
