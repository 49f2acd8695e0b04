"""The front page and the docs as a user meets them: short, links that resolve, the Python example runs."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def fenced_blocks(text: str, lang: str) -> list[str]:
    return re.findall(rf"^```{lang}\n(.*?)^```", text, flags=re.S | re.M)


def tracked_text_files() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    files = []
    for name in out.splitlines():
        p = ROOT / name
        if name.startswith("tests/") or not p.is_file():
            continue
        try:
            files.append((p, p.read_text(encoding="utf-8")))
        except UnicodeDecodeError:
            continue  # binary
    return files


def test_readme_is_a_front_page_whose_first_command_is_the_main_job():
    text = README.read_text()
    assert len(text.splitlines()) <= 160
    blocks = fenced_blocks(text, "bash")
    assert blocks[0].strip().endswith("gpdp reproduce")
    assert blocks[1].strip().endswith("python -m pytest")


RETURN = re.compile(r"(?<![\w.])-?\d{3,5}\.\d(?!\d)")  # a return or score as the tables print it: 2405.7


def test_every_return_the_front_page_quotes_is_in_a_committed_results_file():
    """The README's numbers are copied from the tables the experiments write: each one (one decimal, as the
    tables print them) is in a tracked results/ table or record other than a README, so a mistyped or
    hand-made number on the front page fails here."""
    recorded = set()  # every number in the records, as written and rounded to one decimal (a JSON record's 2405.73)
    for p, text in tracked_text_files():
        if p.is_relative_to(ROOT / "results") and p.name != "README.md" and p.suffix in (".md", ".json", ".csv"):
            for number in re.findall(r"(?<![\w.])-?\d+\.\d+", text):
                recorded.update((number, f"{float(number):.1f}"))
    quoted = set(RETURN.findall(README.read_text()))
    assert len(quoted) > 20, "the README quotes fewer results than it did: is the pattern still right?"
    assert not sorted(n for n in quoted if n not in recorded)


def test_every_relative_link_in_readme_and_docs_resolves():
    pages = [README, *sorted((ROOT / "docs").glob("*.md"))]
    assert len(pages) >= 5
    checked = 0
    for page in pages:
        for target in LINK.findall(page.read_text()):
            if re.match(r"^[a-z]+://|^mailto:|^#", target):
                continue
            path = target.split("#")[0]
            assert (page.parent / path).exists(), f"{page.relative_to(ROOT)} links to missing {target}"
            assert "../shared" not in target, f"{page.relative_to(ROOT)} links outside the repository: {target}"
            checked += 1
    assert checked >= 10


def test_no_tracked_file_tells_history_by_who_worked_when_or_links_the_workshop():
    word = re.compile(r"\bsessions?\b", re.I)
    bad = [f"{p.relative_to(ROOT)}: {m.group(0)}" for p, text in tracked_text_files() for m in [word.search(text)] if m]
    assert not bad, bad
    bad = [str(p.relative_to(ROOT)) for p, text in tracked_text_files() if "../shared" in text]
    assert not bad, bad


def test_the_readme_quick_start_runs_exactly_as_written(tmp_path):
    """No substitutions: what a new user copies into a file is what runs here (about a minute on 2 cores)."""
    (example,) = fenced_blocks(README.read_text(), "python")
    script = tmp_path / "quickstart.py"
    script.write_text(example)
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.strip().splitlines()
    assert [ln.split(":")[0] for ln in lines] == ["shipped GPDP", "tiny GPDP"], proc.stdout
    for ln in lines:  # two finite returns each, and the shipped agent walks (it scores about 4200 normal)
        normal, shifted = (float(part.split()[-1]) for part in ln.split(":", 1)[1].split(","))
        assert normal == normal and shifted == shifted
    assert float(lines[0].split("normal ")[1].split(",")[0]) > 3000
    assert (tmp_path / "runs" / "quickstart-gpdp" / "agent.json").exists()


# docs/python.md's full-scale example at test size: each substitution must apply, so an edited example fails here
# loudly.
SMALL = [("steps=1_000_000", "steps=1_500"), ("size=1_000_000", "size=3_000"),
         ('"runs/gpdp-hopper", steps=100_000', '"runs/gpdp-hopper", steps=100'),
         ('"runs/dql-hopper", steps=100_000', '"runs/dql-hopper", steps=100'), ("episodes=10", "episodes=1")]


@pytest.mark.slow
def test_the_full_scale_python_example_runs_at_test_size(tmp_path):
    (example,) = fenced_blocks((ROOT / "docs" / "python.md").read_text(), "python")
    for old, new in SMALL:
        assert example.count(old) == 1, old
        example = example.replace(old, new)
    script = tmp_path / "example.py"
    script.write_text(example)
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = [ln for ln in proc.stdout.splitlines() if ln.split(" ")[0].endswith("-hopper")]
    assert [ln.split(" ")[0] for ln in lines] == ["gpdp:runs/gpdp-hopper", "dql:runs/dql-hopper",
                                                  "sac-d:runs/sac-hopper"]
    for ln in lines:  # two finite returns each
        assert all(float(x) == float(x) for x in ln.split(" ")[1:3])
    assert (tmp_path / "hopper.npz").exists() and (tmp_path / "runs" / "gpdp-hopper" / "agent.json").exists()


def test_no_finished_run_keeps_its_resumable_state_in_the_repository():
    """A finished run's agent, curve and history are results; its optimiser state, action log and replay buffer
    are only for resuming, so they are tracked while a run is unfinished (to carry it across checkouts) and not
    after."""
    import json

    try:
        tracked = subprocess.run(["git", "ls-files", "results"], cwd=ROOT, capture_output=True, text=True,
                                 check=True).stdout.splitlines()
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    finished_state = []
    for name in tracked:
        path = ROOT / name
        in_log = path.parent.name == "actions" and path.suffix == ".npz"  # a SAC run's chunked action log
        if path.name not in ("state.msgpack", "actions.npz", "replay.npz") and not in_log:
            continue
        run = path.parent.parent if in_log else path.parent
        if (run / "agent.json").exists():  # an offline run with its final agent
            finished_state.append(name)
        elif (run / "loop.json").exists() and (run / "config.json").exists():  # a SAC agent or an offline run
            step = json.loads((run / "loop.json").read_text())["step"]
            config = json.loads((run / "config.json").read_text())
            total = config.get("total_steps", config.get("steps"))  # SAC's env steps, an offline run's updates
            if total is None or step >= total:
                finished_state.append(name)
    assert not finished_state, finished_state
    assert not [n for n in tracked if n.endswith("replay.npz")]


@pytest.mark.parametrize("script", sorted(p.name for p in (ROOT / "experiments").glob("*.py")
                                            if not p.name.startswith("_")))  # _name.py: a helper module
def test_every_experiment_script_answers_help(script):
    proc = subprocess.run([sys.executable, str(ROOT / "experiments" / script), "--help"], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert len(proc.stdout.strip().splitlines()) >= 2, proc.stdout
