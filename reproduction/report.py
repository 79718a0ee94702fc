"""Claim checks and REPORT.md.

Every claim of the paper is checked by a small function of the study results returning a
:class:`ClaimCheck`; :func:`write_report` lays them out per paper section, with the
figures, the settings and the corrections the model makes to the paper.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, NamedTuple, Sequence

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


def write_report(path: Path, header: Sequence[str], sections: Sequence[tuple[str, list[ClaimCheck]]],
                 notes: Sequence[tuple[str, Sequence[str]]], figures: Sequence[str]) -> None:
    """Write REPORT.md: header lines, a summary count, one claims table per section,
    free-text note sections (corrections, settings, provenance) and the figure gallery."""
    all_checks = [c for _, checks in sections for c in checks]
    held = sum(c.holds for c in all_checks)
    lines = list(header)
    lines += ["", f"**{held} of {len(all_checks)} checked claims hold in the model; "
              f"{len(all_checks) - held} do not.**", ""]
    for title, checks in sections:
        lines += [f"## {title}", ""] + claims_table(checks) + [""]
    for title, body in notes:
        lines += [f"## {title}", ""] + list(body) + [""]
    lines += ["## Figures", ""]
    for name in figures:
        lines += [f"![{name}]({name})", ""]
    path.write_text("\n".join(lines))
