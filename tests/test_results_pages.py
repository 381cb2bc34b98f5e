"""The result pages' generated blocks (`unilact results-pages`): the committed pages match their files,
and a block follows the file it is written from."""

import json

import pytest

from unilact import results_pages as rp
from unilact.cli import main
from unilact.errors import UnilactError

TASKS = {"reach-v3": True, "push-v3": True, "drawer-close-v3": False}


def write_eval(root, name, successes):
    tasks = {
        t: {"successes": successes[t], "episodes": 10, "rate": successes[t] / 10, "seen": s} for t, s in TASKS.items()
    }
    seen = [r["rate"] for r in tasks.values() if r["seen"]]
    unseen = [r["rate"] for r in tasks.values() if not r["seen"]]
    path = root / rp.DEMO / rp.DEMO_EVALS[name] / "eval.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        json.dumps(
            {
                "tasks": tasks,
                "seen": sum(seen) / len(seen),
                "unseen": sum(unseen) / len(unseen),
                "settings": {"episodes": 10},
            }
        )
    )


@pytest.fixture
def tiny(tmp_path):
    """A checkout with three evaluations and a page holding the `make demo` table between its markers."""
    for name in rp.DEMO_EVALS:
        write_eval(tmp_path, name, {"reach-v3": 3, "push-v3": 1, "drawer-close-v3": 0})
    page = tmp_path / "docs" / "page.md"
    page.parent.mkdir(parents=True, exist_ok=True)
    page.write_text(
        "Prose before.\n\n<!-- generated: demo-table -->\n<!-- end generated -->\n\n"
        "Episodes: <!-- generated: demo-episodes -->?<!-- end generated --> per task.\n"
    )
    pages = {"docs/page.md": {"demo-table": rp.demo_table, "demo-episodes": rp.demo_episodes}}
    return tmp_path, page, pages


def test_committed_pages_match_their_files():
    assert rp.results_pages(check=True) == [], "run `unilact results-pages` and commit the pages"


def test_a_changed_eval_json_changes_its_block(tiny):
    root, page, pages = tiny
    assert rp.results_pages(root, pages=pages) == [("docs/page.md", "demo-table"), ("docs/page.md", "demo-episodes")]
    text = page.read_text()
    assert text.startswith("Prose before.\n\n<!-- generated: demo-table -->\n| policy | reach | push | seen | unseen |")
    assert (
        "| UniLACT ([eval.json](results/pipeline-cpu/eval-unilact-50ep/eval.json)) | 30 | 10 | **20.0%** | 0.0% |"
        in text
    )
    assert "Episodes: <!-- generated: demo-episodes -->10<!-- end generated --> per task." in text
    assert rp.results_pages(root, check=True, pages=pages) == []

    write_eval(root, "UniLACT", {"reach-v3": 5, "push-v3": 1, "drawer-close-v3": 2})
    assert rp.results_pages(root, check=True, pages=pages) == [("docs/page.md", "demo-table")]
    assert page.read_text() == text  # --check writes nothing
    rp.results_pages(root, pages=pages)
    assert "| 50 | 10 | **30.0%** | 20.0% |" in page.read_text()
    assert "Prose before." in page.read_text()


def test_the_cli_check_names_the_page_and_block(tiny, monkeypatch, capsys):
    root, page, pages = tiny
    monkeypatch.setattr(rp, "BLOCKS", pages)
    assert main(["results-pages", "--root", str(root)]) == 0
    assert main(["results-pages", "--check", "--root", str(root)]) == 0
    write_eval(root, "no latents", {"reach-v3": 0, "push-v3": 0, "drawer-close-v3": 0})
    capsys.readouterr()
    assert main(["results-pages", "--check", "--root", str(root)]) == 1
    assert "docs/page.md: block demo-table differs from its files" in capsys.readouterr().out


def test_markers_and_generators_must_agree(tiny):
    root, page, pages = tiny
    with pytest.raises(UnilactError, match="blocks without a generator: demo-episodes"):
        rp.results_pages(root, pages={"docs/page.md": {"demo-table": rp.demo_table}})
    with pytest.raises(UnilactError, match="generated blocks missing from the page: demo-cost"):
        rp.results_pages(root, pages={"docs/page.md": {**pages["docs/page.md"], "demo-cost": rp.demo_cost}})
    (root / rp.DEMO / "eval-rgb-50ep" / "eval.json").unlink()
    with pytest.raises(UnilactError, match="eval-rgb-50ep/eval.json its numbers come from does not exist"):
        rp.results_pages(root, pages=pages)
