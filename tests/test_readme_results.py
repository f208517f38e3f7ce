"""The README's headline: its figure and every number it states come from a committed report."""

from __future__ import annotations

import json
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _methods(run: str) -> dict:
    return json.loads((ROOT / "docs" / "results" / run / "fig3_cdf" / "numbers.json").read_text())["methods"]


def _headline() -> str:
    text = (ROOT / "README.md").read_text()
    return text[text.index("**What it finds**"):text.index("## Set-up")]


def test_the_readme_shows_a_committed_figure_under_its_opening_paragraph():
    import matplotlib.image

    text = (ROOT / "README.md").read_text()
    first = re.search(r"!\[[^\]]*\]\(([^)]+\.png)\)", text)
    assert first and first.start() < text.index("## Set-up"), "no figure above the set-up section"
    png = ROOT / first.group(1)
    img = matplotlib.image.imread(png)
    assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 500, png
    assert (png.parent / "numbers.json").is_file() and png.parent.parent.joinpath("report.md").is_file()
    for link in re.findall(r"\((docs/results/[^)]+)\)", _headline()):
        assert (ROOT / link).is_file(), link


def test_the_readme_s_ratios_are_the_committed_report_s():
    """Each share of brute force and each ratio the headline states, recomputed from the fig3
    numbers.json of the report it links (ratio of the mean live utilities on the same worlds)."""
    head = " ".join(_headline().split())
    late, paper, dt = _methods("medium_late"), _methods("medium_paper"), _methods("medium_dt_paper")

    def share(m: dict, k: str) -> str:
        return f"{m[k]['mean_ratio_to_brute_force'][0]:.2f}"

    def ratio(m: dict, a: str, b: str) -> str:
        return f"{m[a]['mean'][0] / m[b]['mean'][0]:.2f}x"

    assert f"twin keeps {share(late, 'proposed')} of the exact planner's utility" in head, head
    assert f"keep {share(late, 'ppo_delayed')} and {share(late, 'ppo_erroneous')}" in head, head
    assert f"the twin is {ratio(late, 'proposed', 'ppo_delayed')} and {ratio(late, 'proposed', 'ppo_erroneous')} " \
           "better" in head, head
    assert f"full-knowledge PPO itself keeps {share(late, 'ppo')}" in head, head
    assert f"gives {ratio(paper, 'proposed', 'ppo_delayed')} and {ratio(paper, 'proposed', 'ppo_erroneous')}" in head
    assert f"`scenarios/paper_dt.toml` {ratio(dt, 'proposed', 'ppo_delayed')} and " \
           f"{ratio(dt, 'proposed', 'ppo_erroneous')}" in head, head
    flights = sum(1 for _ in (ROOT / "docs/results/medium_late/fig3_cdf/utilities.csv").open()) - 1
    assert f"{flights // len(late)} live flights per method" in head
