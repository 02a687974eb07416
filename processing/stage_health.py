"""Stage health: each stage's verdict on its own result, so a diverged stage never ships as good.

A stage records one :class:`StageHealth` in the flight's report under ``report["stages"]``:
``{"status": "ok" | "degraded" | "failed" | "skipped", "reasons": [...], "checks": {...}}``.

- ``ok``: every check passed.
- ``degraded``: the stage ran but a check failed; its output was replaced by a simpler sound
  answer (a fallback) or flagged, and ``reasons`` says which and why.
- ``failed``: the stage gave nothing usable and nothing replaced it.
- ``skipped``: the stage did not run (its input is missing, or it is switched off).

``checks`` holds the figures behind the verdict (NIS per window, state ranges ...), so a reader
can judge the threshold as well as the result.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import stats

STATUSES = ("ok", "degraded", "failed", "skipped")
_RANK = {s: i for i, s in enumerate(("skipped", "ok", "degraded", "failed"))}


@dataclass
class StageHealth:
    """The verdict of one stage, with the reasons and the figures behind it."""

    status: str = "ok"
    reasons: list[str] = field(default_factory=list)
    checks: dict = field(default_factory=dict)
    #: what a user should know that does not make the result worse (a declaration that
    #: the data contradict and the stage overrode, say)
    warnings: list[str] = field(default_factory=list)

    def degrade(self, reason: str) -> None:
        """Mark the stage degraded (unless already failed) and keep the reason."""
        if self.status in ("ok", "skipped"):
            self.status = "degraded"
        self.reasons.append(reason)

    def fail(self, reason: str) -> None:
        """Mark the stage failed and keep the reason."""
        self.status = "failed"
        self.reasons.append(reason)

    def warn(self, message: str) -> None:
        """Keep a warning; the status stays."""
        self.warnings.append(message)

    def as_dict(self) -> dict:
        return {"status": self.status, "reasons": list(self.reasons), "checks": self.checks,
                "warnings": list(self.warnings)}


def record(report: dict, stage: str, health: StageHealth) -> None:
    """Store a stage's verdict in a flight report (``report["stages"][stage]``)."""
    if health.status not in STATUSES:
        raise ValueError(f"stage {stage}: unknown status {health.status!r}")
    report.setdefault("stages", {})[stage] = health.as_dict()


def skipped(report: dict, stage: str, reason: str) -> None:
    """Record that a stage did not run, and why."""
    record(report, stage, StageHealth("skipped", [reason]))


def worst(stages: dict) -> str:
    """The overall status of a flight: its worst stage (``ok`` when there is none)."""
    ranked = [s["status"] for s in stages.values() if s["status"] != "skipped"]
    return max(ranked, key=_RANK.__getitem__) if ranked else "ok"


def warnings(stages: dict) -> list[str]:
    """One line per stage that is not ok, ``stage: status (reason; reason)``, and one per
    warning of any stage, ``stage: warning``."""
    out = []
    for name, s in stages.items():
        if s["status"] in ("degraded", "failed"):
            out.append(f"{name}: {s['status']} ({'; '.join(s['reasons']) or 'no reason'})")
        out.extend(f"{name}: {w}" for w in s.get("warnings", []))
    return out


def windowed_nis(nis: np.ndarray, dof: int, window: int, p_band: float = 1e-3,
                 over: float = 5.0) -> dict:
    """Windowed mean NIS against its chi-square band and against ``over`` times ``dof``.

    ``nis``: normalised innovation squared per update (NaN where there was none); each window
    of ``window`` updates has mean NIS ~ chi2(dof * n) / n for a consistent filter with white
    innovations. Real innovations are coloured (turbulence, rate noise), so the band is
    narrower than what a healthy filter shows; ``fraction_over`` (windows whose mean NIS
    exceeds ``over * dof``) is what tells a diverged filter from a slightly optimistic one.
    """
    nis = np.asarray(nis, dtype=float)
    nis = nis[np.isfinite(nis)]
    n_win = nis.size // window
    if n_win == 0:
        return {"windows": 0, "dof": dof, "window": window}
    means = nis[: n_win * window].reshape(n_win, window).mean(axis=1)
    lo = stats.chi2.ppf(p_band / 2, dof * window) / window
    hi = stats.chi2.isf(p_band / 2, dof * window) / window
    return {"windows": int(n_win), "dof": dof, "window": window,
            "band": [float(lo), float(hi)],
            "fraction_above": float(np.mean(means > hi)),
            "fraction_below": float(np.mean(means < lo)),
            "over": over * dof, "fraction_over": float(np.mean(means > over * dof)),
            "worst_mean": float(means.max()), "median_mean": float(np.median(means))}
