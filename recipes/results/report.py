"""Every Markdown table of one profile's rows, in the order RESULTS.md and ``tables=FILE`` show them."""
from __future__ import annotations

from .claims import CLAIM_MIN_TRAJECTORIES, CLAIM_MIN_WINS, CLAIM_PAIRS, c2l_claims_table, dml_il_claims_table
from .names import POLICY_SETTINGS
from .tables import (PAIRED_BASELINES, evaluation_noise_table, iv_table, paired_table, policy_table,
                     training_time_table, wall_times)


def tables_markdown(iv: dict, policy: dict, *, profile: str, mse_key: str, baselines=PAIRED_BASELINES,
                    paired: bool = True) -> str:
    """Every Markdown table of one profile's rows: T1 accuracy, then per T2 setting the mean ± std table,
    the paired comparisons with ``baselines``, the evaluation-noise table and the training times
    (:func:`training_time_table`), then the C2L paper's claim
    (:func:`c2l_claims_table`), DML-IL's (:func:`dml_il_claims_table`) and the cell wall times."""
    parts = []
    if iv:
        parts += ["## T1: identification accuracy, exact / valid (datasets)\n", iv_table(iv), ""]
        long_horizon = iv_table(iv, weights="normalized")
        if long_horizon:
            parts += ["## T1: DML-IL's long-horizon regime (c_j = 1/sqrt(d)), exact / valid (datasets)\n",
                      long_horizon, ""]
        parts += ["Cell wall times:\n", wall_times(iv), ""]
    for setting in POLICY_SETTINGS:
        table = policy_table(policy, setting, mse_key=mse_key)
        if not table:
            continue
        parts += [f"## T2: {setting}\n", table, ""]
        if paired:
            tables = [paired_table(policy, setting, metric=m, baselines=baselines)
                      for m in (mse_key, "return", "gain_error")]
            parts += [f"### T2: {setting}, paired by seed\n", *[t for t in tables if t], ""]
        noise = evaluation_noise_table(policy, setting)
        if noise:
            parts += [f"### T2: {setting}, evaluation noise vs seed spread\n", noise, ""]
        times = training_time_table(policy, setting)
        if times:
            parts += [f"### T2: {setting}, training time\n", times, ""]
    c2l_claims = c2l_claims_table(policy, mse_key=mse_key)
    if c2l_claims:
        parts += [f"## T2: C2L's paper claim (C2L and C2L* beat BC, DoubIL and ResiduIL in ≥ {CLAIM_MIN_WINS} of "
                  f"{CLAIM_PAIRS} paired seeds from N = {CLAIM_MIN_TRAJECTORIES} on), confounded\n", c2l_claims, ""]
    claims = dml_il_claims_table(policy, mse_key=mse_key)
    if claims:
        parts += ["## T2: DML-IL against its paper's claim (best in every env)\n", claims, ""]
    if policy:
        parts += ["Cell wall times:\n", wall_times(policy), ""]
    return "\n".join(parts) + "\n"
