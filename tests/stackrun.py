"""What the stack tests accept from a finished ``hil run``."""

from __future__ import annotations

import json
import subprocess
from collections.abc import Callable

import pytest


def assert_run_completed(returncode: int, stdout: str, stderr: str, *, clean: bool = True) -> dict:
    """``hil run`` finished (and, with ``clean``, every process exited 0); returns the summary.

    Exit 3 (the run is ``invalid``: the host did not hold the rig's timing budget, e.g. while
    other work loads it) is accepted by tests whose subject is something else (fail-safe
    reactions, shutdown): their own bounds still apply to what was measured. A test of the rig
    itself, or of a valid and stable run, asserts exit 0.
    """
    assert returncode in (0, 3), stderr[-3000:]
    summary = json.loads(stdout)
    if returncode == 3:
        assert summary["verdict"] == "invalid" and summary["rig"]["status"] == "invalid", summary.get("rig")
        print("rig invalid (accepted here):", summary["rig"].get("reasons"))
    if clean:
        assert set(summary["exit_codes"].values()) == {0}, summary["exit_codes"]
    return summary


def run_on_a_valid_rig(run: Callable[[int], subprocess.CompletedProcess], *, attempts: int = 2
                       ) -> tuple[subprocess.CompletedProcess, dict]:
    """``run(attempt)`` (a ``hil run ... --json``) until its rig is valid, at most ``attempts``
    times; returns the last process and summary, or skips the test when no attempt was valid.

    For tests whose subject needs a valid rig (a controller verdict, an agreement with the
    simulator) at the paper's rate: this VM's speed varies 2-3x within a day, and on a slow spell
    the stack honestly overruns its budget and says ``invalid`` (exit 3). That is not this test's
    subject; an invalid run must still name who fell behind and print no controller verdict. A
    skip says why in the test report (``-ra``).
    """
    reasons: list = []
    for attempt in range(attempts):
        proc = run(attempt)
        assert proc.returncode in (0, 3), proc.stderr[-3000:]
        summary = json.loads(proc.stdout)
        if proc.returncode == 0:
            assert summary["rig"]["status"] == "valid", summary["rig"]
            return proc, summary
        assert summary["verdict"] == "invalid" and summary["rig"]["behind"], summary["rig"]
        assert "growth_rate" not in summary and "oscillation_ratio" not in summary, summary
        reasons = summary["rig"]["reasons"]
        print(f"attempt {attempt + 1}: rig invalid: {reasons}")
    pytest.skip(f"the rig was invalid in {attempts} attempts on this host (a slow spell): {reasons[:3]}")


def timing_problems(summary: dict, *, max_fraction: float = 0.02) -> list[str]:
    """What makes a run's rig invalid beyond overrun ticks on a slow host (empty when none): any
    reason other than overruns, and overruns of more than ``max_fraction`` of a process's ticks
    (the rig's own threshold is 0.5 %). For tests whose subject sits beside the control path (a
    live view, a fuzzer): a disturbance of theirs would show as stale samples, late relay output
    or a lost recording, or as overruns far beyond a slow host's."""
    rig = summary["rig"]
    if rig["status"] == "valid":
        return []
    problems = [r for r in rig["reasons"] if " overran " not in r]
    problems += [f"{name} overran {p['overrun_fraction']:.1%} of its ticks" for name, p in rig["processes"].items()
                 if p.get("overrun_fraction", 0.0) > max_fraction]
    return problems


def judge_beside_the_control_path(problems: list[str], control: Callable[[], subprocess.CompletedProcess],
                                  subject: str) -> None:
    """Decide a timing claim that every attempt with ``subject`` (a live view, a fuzzer) left open:
    their rigs were invalid beyond a slow host's overruns (``problems``, the last attempt's). The
    same run without ``subject`` (``control()``, a ``hil run ... --json``) decides: if its rig
    holds, ``subject`` disturbed the control path and the test fails; if not, the host could not
    run the rig at all (this VM has spells in which most of its CPU is stolen) and the claim is
    undecided: the test is skipped, saying so in the report (``-ra``)."""
    proc = control()
    assert proc.returncode in (0, 3), proc.stderr[-3000:]
    without = timing_problems(json.loads(proc.stdout))
    assert without, f"the rig held its timing without {subject} and not with it: {problems}"
    pytest.skip(f"the rig was invalid with {subject} and without it (a slow spell of this host): the claim that "
                f"{subject} leaves the control path alone is undecided; the test's other checks passed. "
                f"With: {problems[:3]}; without: {without[:3]}")


# What a short run of a stable controller on the real stack may be judged: `paper_case2`'s slow
# mode (about 0.84 Hz, lightly damped through the drivers' quantisation) needs about 20 s of
# response before the verdict decides, and the stack tests that are about wiring, recording or
# fail-safes run 10-16 s. They accept `inconclusive` but never `unstable`; test_e2e runs long
# enough to decide and asserts `stable`.
NOT_UNSTABLE = ("stable", "inconclusive")


def assert_not_unstable(summary: dict, *, invalid_ok: bool = False) -> None:
    """The verdict of a short run of a stable controller: ``stable`` or ``inconclusive``
    (``invalid`` too, with ``invalid_ok``), and an inconclusive one names the longer run that
    would decide."""
    allowed = NOT_UNSTABLE + (("invalid",) if invalid_ok else ())
    assert summary["verdict"] in allowed, (summary["verdict"], summary.get("verdict_reason"))
    if summary["verdict"] == "inconclusive":
        assert summary.get("duration_to_decide_s", 0) > summary.get("duration_s", 0), summary
        print("inconclusive (accepted here):", summary.get("verdict_reason"))
