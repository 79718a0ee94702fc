"""Claim checks and REPORT.md.

Every claim of the paper is checked by a small function of the study results returning a
:class:`ClaimCheck`; :func:`write_report` lays them out per paper section, with the
figures, the settings and the corrections the model makes to the paper.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import NamedTuple

FIG_DPI = 120


class ClaimCheck(NamedTuple):
    """One claim of the paper against the model."""

    claim: str
    """the paper's statement (quoted or closely paraphrased, with its section)"""
    finding: str
    """what the model shows, with numbers"""
    holds: bool
    """True when the model supports the claim"""
    figure: str | None
    """file name (in the output folder) of the figure that shows it"""


def save_figure(fig, out: Path, stem: str) -> str:
    """Save ``fig`` as ``stem.png`` and ``stem.svg`` in ``out``; returns the PNG name."""
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / f"{stem}.png", dpi=FIG_DPI)
    fig.savefig(out / f"{stem}.svg")
    plt.close(fig)
    return f"{stem}.png"


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def claims_table(checks: Iterable[ClaimCheck]) -> list[str]:
    lines = ["| Claim | What the model shows | Figure | Holds |", "|---|---|---|---|"]
    for c in checks:
        fig = f"[{c.figure}]({c.figure})" if c.figure else "-"
        lines.append(f"| {_cell(c.claim)} | {_cell(c.finding)} | {fig} | {'yes' if c.holds else '**no**'} |")
    return lines


class ClaimCount(NamedTuple):
    """How many rows hold: the paper's claims and the rows beyond the paper, kept apart."""

    paper_held: int
    paper_total: int
    beyond_held: int
    beyond_total: int

    @classmethod
    def of(cls, paper: Sequence[tuple[str, list[ClaimCheck]]],
           beyond: Sequence[tuple[str, list[ClaimCheck]]]) -> ClaimCount:
        p = [c for _, checks in paper for c in checks]
        b = [c for _, checks in beyond for c in checks]
        return cls(sum(c.holds for c in p), len(p), sum(c.holds for c in b), len(b))

    @property
    def headline(self) -> str:
        """The summary sentence: the paper's claims only, the other rows counted apart."""
        return (f"{self.paper_held} of the paper's {self.paper_total} checked claims hold in the model; "
                f"{self.paper_total - self.paper_held} do not. Beyond the paper: {self.beyond_held} of "
                f"{self.beyond_total} further checks hold.")


def write_report(path: Path, header: Sequence[str], paper: Sequence[tuple[str, list[ClaimCheck]]],
                 beyond: Sequence[tuple[str, list[ClaimCheck]]], notes: Sequence[tuple[str, Sequence[str]]],
                 figures: Sequence[str]) -> ClaimCount:
    """Write REPORT.md: header lines, the summary count (:class:`ClaimCount`), one claims
    table per section (the paper's sections, then those beyond it), free-text note sections
    (corrections, settings, provenance) and the figure gallery; returns the count."""
    count = ClaimCount.of(paper, beyond)
    lines = list(header) + ["", f"**{count.headline}**", ""]
    for title, checks in (*paper, *beyond):
        lines += [f"## {title}", ""] + claims_table(checks) + [""]
    for title, body in notes:
        lines += [f"## {title}", ""] + list(body) + [""]
    lines += ["## Figures", ""]
    for name in figures:
        lines += [f"![{name}]({name})", ""]
    path.write_text("\n".join(lines))
    return count
