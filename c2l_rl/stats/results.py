"""Result types of Stage I: one :class:`LagTest` per candidate lag, collected in :class:`IVSearchResult`.

Every lag records each test that was asked for (:class:`TestOutcome`): whether it ran, its
statistic, degrees of freedom and p-value, or why it did not run. ``IVSearchResult.table()`` prints
them side by side.

Examples:
    >>> from c2l_rl.stats.results import IVSearchResult, LagTest, TestOutcome
    >>> t1 = LagTest(1, 900, 18, 1e-6, True, (TestOutcome("moment", 50.0, 8, 1e-6),))
    >>> t2 = LagTest(2, 880, 17, 0.4, False, (TestOutcome("moment", 7.0, 8, 0.4),))
    >>> result = IVSearchResult(lag=2, alpha=0.01, tests=(t1, t2), regression="kernel",
    ...                         instrument="state_action", test="moment", block_length=50)
    >>> result.lag, result.p_values
    (2, [1e-06, 0.4])
    >>> result.calibrated is None        # no placebo lag was tested
    True
    >>> placebo = (LagTest(3, 860, 17, 0.7, False, (TestOutcome("moment", 5.0, 8, 0.7),)),)
    >>> checked = IVSearchResult(lag=2, alpha=0.01, tests=(t1, t2), regression="kernel", instrument="state_action",
    ...                          test="moment", block_length=50, placebo=placebo)
    >>> checked.placebo_p_value, checked.calibrated
    (0.7, True)
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from c2l_rl.stats.block_null import bonferroni
from c2l_rl.stats.model_selection import RegressionSelection

__all__ = ["IVSearchResult", "LagTest", "TestOutcome"]


@dataclass(frozen=True)
class TestOutcome:
    """One independence test of one lag.

    Attributes:
        name: ``"moment"`` (the over-identification moment test) or ``"hsic"``.
        statistic: the test statistic (``nan`` when it did not run).
        df: degrees of freedom of the moment test's Wald statistic (0 for HSIC or when it did not run).
        p_value: its p-value (``nan`` when it did not run).
        used: whether the p-value enters the lag's decision.
        note: what the test looked at, or why it did not run.
    """

    __test__ = False  # not a pytest class

    name: str
    statistic: float
    df: int
    p_value: float
    used: bool = True
    note: str = ""

    @property
    def ran(self) -> bool:
        return not math.isnan(self.p_value)


@dataclass(frozen=True)
class LagTest:
    """The test of one candidate lag.

    Attributes:
        lag: ``k``.
        num_pairs: pairs ``(s_t, a_t, z_t)`` used.
        num_blocks: blocks of the serial-dependence null.
        p_value: the lag's p-value (the Bonferroni combination of the tests marked ``used``).
        reject: ``p_value <= alpha``.
        tests: every test asked for, in order.
    """

    lag: int
    num_pairs: int
    num_blocks: int
    p_value: float
    reject: bool
    tests: tuple[TestOutcome, ...] = ()

    def outcome(self, name: str) -> TestOutcome | None:
        """The test called ``name``, or ``None`` if it was not asked for."""
        return next((t for t in self.tests if t.name == name), None)

    def _field(self, name: str, field: str, missing):
        test = self.outcome(name)
        return missing if test is None else getattr(test, field)

    @property
    def hsic_statistic(self) -> float:
        return self._field("hsic", "statistic", math.nan)

    @property
    def hsic_p_value(self) -> float:
        return self._field("hsic", "p_value", math.nan)

    @property
    def moment_statistic(self) -> float:
        return self._field("moment", "statistic", math.nan)

    @property
    def moment_df(self) -> int:
        return self._field("moment", "df", 0)

    @property
    def moment_p_value(self) -> float:
        return self._field("moment", "p_value", math.nan)


def _fmt(value: float, spec: str) -> str:
    width = spec.split(".")[0]
    return f"{'-':>{width}}" if math.isnan(value) else format(value, spec)


@dataclass(frozen=True)
class IVSearchResult:
    """Outcome of :func:`c2l_rl.stats.ab_criterion.find_valid_iv`.

    Attributes:
        lag: the first lag not rejected, or ``None`` when every tested lag was rejected.
        alpha: level of each lag's test.
        tests: one :class:`LagTest` per tested lag, in order.
        regression: the IV regression ``l`` (``"linear"``, ``"kernel"``, ``"mlp"``).
        instrument: ``"state_action"`` or ``"state"``.
        test: which tests decide: ``"moment"``, ``"hsic"`` or ``"combined"``.
        block_length: pairs per block of the serial-dependence nulls.
        details: settings chosen from the data (folds, directions, ...), for the record.
        placebo: the tests of the placebo lags ``max_lag + 1, ...``, run after the search with the same
            test and level. They are valid instruments whenever the confounding lasts at most
            ``max_lag + 1`` steps (the premise of searching ``1..max_lag``), so a calibrated test rejects
            them with probability at most ``alpha`` (Bonferroni).
        placebo_note: why fewer placebo lags than asked for were tested (too few pairs or blocks).
        selection: with ``regression="auto"``, how the class of ``l`` was chosen (the
            :class:`~c2l_rl.stats.model_selection.RegressionSelection`: held-out loss of each class, the
            rule); ``None`` when the caller named the regression.
    """

    lag: int | None
    alpha: float
    tests: tuple[LagTest, ...]
    regression: str
    instrument: str
    test: str
    block_length: int
    details: tuple[tuple[str, object], ...] = ()
    placebo: tuple[LagTest, ...] = ()
    placebo_note: str = ""
    selection: RegressionSelection | None = None

    @property
    def placebo_p_value(self) -> float:
        """Bonferroni combination of the placebo lags' p-values (``nan`` when none was tested)."""
        return bonferroni([t.p_value for t in self.placebo])

    @property
    def calibrated(self) -> bool | None:
        """``False`` when the placebo check rejects (the p-values are not to be trusted on these data),
        ``True`` when it passes, ``None`` when no placebo lag was tested."""
        if not self.placebo:
            return None
        return bool(self.placebo_p_value > self.alpha)

    @property
    def regression_losses(self) -> dict[str, float]:
        """``{class: held-out loss}`` of ``regression="auto"``'s choice (empty when the regression was named)."""
        return dict(self.selection.losses) if self.selection is not None else {}

    @property
    def lags(self) -> list[int]:
        return [t.lag for t in self.tests]

    @property
    def p_values(self) -> list[float]:
        return [t.p_value for t in self.tests]

    @property
    def statistics(self) -> list[float]:
        """The statistic of the first deciding test of each lag."""
        out = []
        for t in self.tests:
            used = [o for o in t.tests if o.used]
            out.append(used[0].statistic if used else math.nan)
        return out

    @property
    def num_pairs(self) -> list[int]:
        return [t.num_pairs for t in self.tests]

    def table(self) -> str:
        """Per lag: pairs, blocks, the lag's p-value and every test (statistic, df, p-value); the lag is marked.

        A test that did not run shows ``-`` and its reason below the table; ``*`` marks the tests that
        decide (their Bonferroni combination is the lag's p-value). The placebo lags follow, then the
        placebo check's verdict.
        """
        names = []
        for t in self.tests + self.placebo:
            for o in t.tests:
                if o.name not in names:
                    names.append(o.name)
        head = f"{'lag':>4} {'pairs':>8} {'blocks':>6} {'p-value':>10}"
        for name in names:
            head += f" {name + ' stat':>13} {'df':>4} {name + ' p':>10}"
        lines = [head, "-" * (len(head) + 30)]
        notes = []
        for t, is_placebo in [(t, False) for t in self.tests] + [(t, True) for t in self.placebo]:
            row = f"{t.lag:>4} {t.num_pairs:>8} {t.num_blocks:>6} {t.p_value:>10.3g}"
            for name in names:
                o = t.outcome(name)
                if o is None:
                    row += f" {'':>13} {'':>4} {'':>10}"
                    continue
                mark = "*" if o.used else " "
                row += (f" {_fmt(o.statistic, '13.4g')} {o.df if o.df else '-':>4} "
                        f"{_fmt(o.p_value, '9.3g')}{mark}")
                if o.note and not o.ran:
                    notes.append(f"lag {t.lag}, {name}: did not run ({o.note})")
            decision = "reject" if t.reject else "accept"
            if is_placebo:
                decision = "placebo, " + ("rejects" if t.reject else "passes")
            elif t.lag == self.lag:
                decision += "  <- instrument s_{t-%d}" % t.lag
            lines.append(f"{row}  {decision}")
        lines.append(f"p-value decides: a lag fails when it is below alpha = {self.alpha:.3g}. It combines the tests "
                     "marked *; a test without * is only reported, and its p-value decides nothing.")
        first_notes = {o.name: o.note for o in self.tests[0].tests if o.note and o.ran} if self.tests else {}
        for name, note in first_notes.items():
            lines.append(f"{name}: {note}")
        lines.extend(notes)
        if self.selection is not None:
            lines.append(self.selection.summary())
        lines.append(self._placebo_line())
        return "\n".join(lines)

    def _placebo_line(self) -> str:
        if not self.placebo:
            return "placebo check: not run" + (f" ({self.placebo_note})" if self.placebo_note else "")
        lags = ", ".join(str(t.lag) for t in self.placebo)
        verdict = "passes" if self.calibrated else "REJECTS: the p-values are not calibrated on these data"
        return (f"placebo check (lags {lags}, valid if the confounding lasts <= {self.placebo[0].lag + 1} steps): "
                f"p = {self.placebo_p_value:.3g}, {verdict}")

    def __repr__(self) -> str:
        chosen = "None (every lag rejected)" if self.lag is None else str(self.lag)
        return (
            f"IVSearchResult(lag={chosen}, alpha={self.alpha:g}, regression={self.regression!r}, "
            f"instrument={self.instrument!r}, test={self.test!r}, block_length={self.block_length})\n"
            + self.table()
        )
