"""`unilact compare`: hand-trained runs' eval.json files, several seeds per name (synthetic results)."""

import json

import numpy as np
import pytest

from test_paired import result
from unilact.cli import main
from unilact.errors import UnilactError
from unilact.eval.compare import compare_markdown, compare_results, load_result, parse_spec

SEEN = {"reach-v3", "push-v3"}


SETTINGS = {
    "seed": 0,
    "seed_stream": "eval_seed",
    "episodes": 20,
    "max_steps": 150,
    "execute": 5,
    "execute_setting": None,
    "num_envs": 5,
    "camera": "near",
    "resolution": 64,
    "instructions": "train",
    "decode": True,
}


def policy(first: dict[str, int], n: int = 20) -> dict:
    """Solves the first `first[task]` of the `n` layouts of each task (same layouts for every policy),
    evaluated with SETTINGS."""
    return {**result({t: list(np.arange(n) < k) for t, k in first.items()}, SEEN), "settings": dict(SETTINGS)}


def write(tmp_path, name: str, r: dict, folder: bool = False) -> str:
    path = tmp_path / name
    if folder:
        path.mkdir()
        (path / "eval.json").write_text(json.dumps(r))
        return str(path)
    path.write_text(json.dumps(r))
    return str(path)


def test_seed_means_differences_and_files(tmp_path, capsys):
    a0 = write(tmp_path, "a0.json", policy({"reach-v3": 16, "push-v3": 12, "drawer-close-v3": 4}))
    a1 = write(tmp_path, "a1", policy({"reach-v3": 12, "push-v3": 8, "drawer-close-v3": 4}), folder=True)
    b0 = write(tmp_path, "b0.json", policy({"reach-v3": 4, "push-v3": 4, "drawer-close-v3": 4}))
    out, js, png = tmp_path / "r" / "cmp.md", tmp_path / "cmp.json", tmp_path / "cmp.png"
    rc = main(
        [
            "compare",
            f"big={a0},{a1}",
            f"small={b0}",
            "--out",
            str(out),
            "--json",
            str(js),
            "--plot",
            str(png),
            "--n-boot",
            "2000",
        ]
    )
    assert rc == 0
    s = json.loads(js.read_text())
    big = s["variants"]["big"]
    assert big["seeds"] == 2 and big["per_task"]["reach-v3"] == pytest.approx(0.7)  # (16 + 12) / 2 of 20
    assert big["seen"]["mean"] == pytest.approx((0.7 + 0.5) / 2)  # seeds' seen means 0.7 and 0.5
    assert big["seen"]["std"] == pytest.approx(np.std([0.7, 0.5], ddof=1))
    assert s["variants"]["small"]["seen"]["lo"] is None  # one seed: no interval
    seen = [p for p in s["pairs"] if p["split"] == "seen"][0]
    assert (seen["a"], seen["b"]) == ("big", "small") and seen["diff"] == pytest.approx(0.6 - 0.2)
    unseen = [p for p in s["pairs"] if p["split"] == "unseen"][0]
    assert unseen["diff"] == 0.0 and not unseen["differs"]
    assert s["seed_spread"]["sigma"] == pytest.approx(np.std([0.7, 0.5], ddof=1)) and s["seed_spread"]["dof"] == 1
    text = out.read_text()
    assert text == capsys.readouterr().out
    assert "| variant | seeds | reach | push | drawer-close (unseen) | seen | unseen |" in text
    assert "| big | 2 | 70 | 50 | 20 | 60.0 [0.0, 100.0] | 20.0 [20.0, 20.0] |" in text  # t(0.975, 1) cut at 0/100
    assert (seen["method"], seen["df"]) == ("t", 1)  # two seeds against one: the t over seeds, df 1
    assert "Coverage: intervals over training seeds" in text and "episodes only" not in text
    assert "Policy head: not recorded in these eval.json files" in text  # synthetic results name no policy
    assert png.stat().st_size > 1000 and not list(tmp_path.glob("*.tmp*"))


def test_a_pair_with_a_lone_seed_takes_the_df_of_the_whole_family_and_the_others_their_own():
    big = [policy({"reach-v3": k, "push-v3": k}) for k in (14, 10)]
    small = [policy({"reach-v3": 4, "push-v3": 4})]
    mid = [policy({"reach-v3": k, "push-v3": k}) for k in (6, 8, 10)]
    s = compare_results({"big": big, "small": small, "mid": mid}, n_boot=500)
    seen = {(p["a"], p["b"]): p for p in s["pairs"] if p["split"] == "seen"}
    assert s["seed_spread"]["dof"] == 3  # big 1 + mid 2; the lone seed adds none
    assert seen["big", "small"]["df"] == seen["small", "mid"]["df"] == 3 and seen["big", "small"]["method"] == "t"
    assert 1 < seen["big", "mid"]["df"] < 3  # seeds on both sides: Welch on the pair's own, not the family's
    pair = compare_results({"big": big, "small": small}, n_boot=500)["pairs"][0]  # the pair alone: df 1
    width = [p["ci95"][1] - p["ci95"][0] for p in (pair, seen["big", "small"])]
    assert pair["df"] == 1 and width[0] > width[1]


def test_one_seed_each_says_the_spread_is_unmeasured():
    a = policy({"reach-v3": 15, "push-v3": 15})
    b = policy({"reach-v3": 5, "push-v3": 5})
    s = compare_results({"a": [a], "b": [b]}, n_boot=500)
    text = compare_markdown(s)
    assert s["seed_spread"]["sigma"] is None and "unmeasured" in text
    assert "| unseen" not in text  # no unseen task, no unseen column or row
    assert [p["split"] for p in s["pairs"]] == ["seen"] and s["pairs"][0]["differs"]
    assert s["pairs"][0]["method"] == "episodes"
    assert "Coverage: intervals over episodes only; training-seed variance not included" in text


def test_results_on_other_layouts_are_refused(tmp_path, capsys):
    a = write(tmp_path, "a.json", policy({"reach-v3": 5, "push-v3": 5}))
    other = result({"reach-v3": [True] * 20, "push-v3": [True] * 20}, SEEN, seed0=7)
    b = write(tmp_path, "b.json", {**other, "settings": dict(SETTINGS)})
    assert main(["compare", f"a={a}", f"b={b}"]) == 2
    err = capsys.readouterr().err
    assert "b.json (b)" in err and "not paired" in err and "other layouts" in err


def test_evaluations_with_other_step_limits_are_refused(tmp_path, capsys):
    a, b = policy({"reach-v3": 5, "push-v3": 5}), policy({"reach-v3": 6, "push-v3": 5})
    a["settings"]["max_steps"], b["settings"]["max_steps"] = 150, 250
    assert main(["compare", f"a={write(tmp_path, 'a.json', a)}", f"b={write(tmp_path, 'b.json', b)}"]) == 2
    err = capsys.readouterr().err
    assert "a.json (a) and" in err and "b.json (b)" in err and "settings.max_steps: 150 vs 250" in err


def test_a_comparison_across_a_setting_on_purpose_says_so(tmp_path, capsys):
    a, b = policy({"reach-v3": 5, "push-v3": 5}), policy({"reach-v3": 6, "push-v3": 5})
    b["settings"]["camera"] = "workspace"
    files = [f"a={write(tmp_path, 'a.json', a)}", f"b={write(tmp_path, 'b.json', b)}"]
    assert main(["compare", *files]) == 2 and "settings.camera: 'near' vs 'workspace'" in capsys.readouterr().err
    assert main(["compare", *files, "--across", "camera"]) == 0
    assert "Compared across settings.camera ('near', 'workspace')" in capsys.readouterr().out
    b["settings"]["max_steps"] = 250  # only the named setting may differ
    files[1] = f"b={write(tmp_path, 'b.json', b)}"
    assert main(["compare", *files, "--across", "camera"]) == 2 and "max_steps" in capsys.readouterr().err


def test_bad_arguments_and_files_name_the_problem(tmp_path):
    with pytest.raises(UnilactError, match="NAME=EVAL"):
        parse_spec("runs/a/eval.json")
    with pytest.raises(UnilactError, match="no such eval.json"):
        load_result(tmp_path / "missing")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(UnilactError, match="bad.json: not JSON"):
        load_result(tmp_path / "bad.json")
    r = policy({"reach-v3": 3})
    del r["tasks"]["reach-v3"]["per_episode"]
    (tmp_path / "old.json").write_text(json.dumps(r))
    with pytest.raises(UnilactError, match=r"tasks.reach-v3 has no 'per_episode'"):
        load_result(tmp_path / "old.json")
    good = write(tmp_path, "g.json", policy({"reach-v3": 3}))
    assert main(["compare", f"a={good}", f"a={good}"]) == 2  # a name twice


def test_tasks_restricts_every_result_and_recomputes_its_means(tmp_path, capsys):
    wide = write(tmp_path, "wide.json", policy({"reach-v3": 16, "push-v3": 4, "drawer-close-v3": 10}))
    narrow = write(tmp_path, "narrow.json", policy({"reach-v3": 8, "push-v3": 4}))
    assert main(["compare", f"wide={wide}", f"narrow={narrow}", "--n-boot", "200"]) == 2  # other task sets
    assert "not paired" in capsys.readouterr().err
    js = tmp_path / "cmp.json"
    rc = main(
        [
            "compare",
            f"wide={wide}",
            f"narrow={narrow}",
            "--tasks",
            "reach-v3,push-v3",
            "--json",
            str(js),
            "--n-boot",
            "200",
        ]
    )
    assert rc == 0
    s = json.loads(js.read_text())
    assert list(s["variants"]["wide"]["per_task"]) == ["reach-v3", "push-v3"]
    assert s["variants"]["wide"]["seen"]["mean"] == pytest.approx((0.8 + 0.2) / 2)
    assert s["variants"]["wide"]["unseen"]["mean"] is None and s["pairs"][0]["diff"] == pytest.approx(0.2)
    assert main(["compare", f"wide={wide}", f"narrow={narrow}", "--tasks", "drawer-close-v3"]) == 2
    assert "narrow.json has no task drawer-close-v3" in capsys.readouterr().err


def provenance(
    r: dict, sha: str, commit: str = "c0", torch: str = "2.13.0", lam: str | None = "l0", variant: str = "unilarn"
) -> dict:
    """`r` as evaluated from a policy of weights `sha` and LAM `lam` by code `commit` on `torch`."""
    return {
        **r,
        "code": {"commit": commit, "dirty": False},
        "torch": torch,
        "policy": {
            "path": f"runs/{sha}",
            "sha256": sha,
            "variant": variant,
            "lam": {"path": "runs/lam", "sha256": lam} if lam else None,
        },
    }


@pytest.mark.parametrize(
    "change, named",
    [
        (lambda a, b: b.pop("settings"), "b.json (b) records no `settings`"),
        (lambda a, b: b["settings"].pop("num_envs"), "b.json (b) does not record settings.num_envs"),
        (lambda a, b: b["settings"].update(num_envs=1), "settings.num_envs: 5 vs 1"),
        (lambda a, b: b["settings"].update(seed_stream="other"), "settings.seed_stream: 'eval_seed' vs 'other'"),
        (lambda a, b: b.update(provenance(b, "w1", commit="c1")), "code (commit, uncommitted changes) differs"),
        (lambda a, b: b.update(provenance(b, "w1", torch="2.7.0")), "torch differs ('2.13.0' vs '2.7.0')"),
        (lambda a, b: b.update(provenance(b, "w1", lam="l1")), "policy.lam.sha256 differs ('l0' vs 'l1')"),
        (lambda a, b: b.update(provenance(b, "w0")), "the same policy twice (policy.sha256 w0"),
        (lambda a, b: b.pop("code"), "b.json (b) does not record code"),
    ],
)
def test_a_comparison_refuses_what_it_cannot_check_or_what_differs_naming_both_files(tmp_path, capsys, change, named):
    a = provenance(policy({"reach-v3": 5, "push-v3": 5}), "w0")
    b = provenance(policy({"reach-v3": 6, "push-v3": 5}), "w1")
    change(a, b)
    files = [f"a={write(tmp_path, 'a.json', a)}", f"b={write(tmp_path, 'b.json', b)}"]
    assert main(["compare", *files]) == 2
    err = capsys.readouterr().err
    assert named in err and "a.json (a) and " in err and "b.json (b)" in err, err


def test_policies_of_other_variants_have_other_lams_and_a_field_can_be_compared_across(tmp_path, capsys):
    a = provenance(policy({"reach-v3": 5, "push-v3": 5}), "w0")
    rgb = provenance(policy({"reach-v3": 6, "push-v3": 5}), "w1", lam="l1", variant="rgb")
    none = provenance(policy({"reach-v3": 6, "push-v3": 5}), "w2", lam=None, variant="none")
    assert (
        main(
            [
                "compare",
                f"a={write(tmp_path, 'a.json', a)}",
                f"rgb={write(tmp_path, 'rgb.json', rgb)}",
                f"none={write(tmp_path, 'none.json', none)}",
                "--n-boot",
                "200",
            ]
        )
        == 0
    )
    capsys.readouterr()
    later = provenance(policy({"reach-v3": 6, "push-v3": 5}), "w3", commit="c1")
    files = [f"a={write(tmp_path, 'a.json', a)}", f"later={write(tmp_path, 'later.json', later)}", "--n-boot", "200"]
    assert main(["compare", *files]) == 2
    assert main(["compare", *files, "--across", "code"]) == 0
    assert "Compared across code (" in capsys.readouterr().out


def test_a_refusal_inside_seed_difference_names_its_files(tmp_path):
    from unilact.eval.study_stats import seed_difference

    a = load_result(write(tmp_path, "a.json", policy({"reach-v3": 5, "push-v3": 5})))
    b = policy({"reach-v3": 6, "push-v3": 5})
    b["settings"]["max_steps"] = 250
    b = load_result(write(tmp_path, "b.json", b))
    with pytest.raises(UnilactError, match=r"a.json and .*b.json: not paired: .*settings.max_steps: 150 vs 250"):
        seed_difference([a], [b], seen=True)
