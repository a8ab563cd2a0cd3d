"""Rendering of ``report.md``: one function per section, text from the run only.

Every sentence is built from the run's results (the :class:`ReportContext`
that :func:`ccm_casadi.report.write_report` assembles) or comes from the
scenario's optional ``[report] notes``; nothing here is specific to one plant.
Each section function returns a list of Markdown lines; :func:`render` joins
them in order.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass

import numpy as np

from .interval import lower_text, upper_text

__all__ = ["ReportContext", "render", "header", "training", "verified_certificate",
           "sampled_check", "common_baseline", "common_comparison", "online", "noise",
           "lemma", "loop_table", "c_export"]

#: How each ``TrainingSettings.hessian`` solves a round, for the training paragraph.
_HESSIAN_TEXT = {
    "gauss-newton": "one IPOPT solve per round with a damped Gauss–Newton Hessian",
    "limited-memory": "one IPOPT solve per round with IPOPT's limited-memory (L-BFGS) Hessian",
    "proximal": "a proximal outer loop of short IPOPT solves with a Gauss–Newton Hessian",
}


@dataclass
class ReportContext:
    """Everything the sections read.

    Attributes
    ----------
    scenario : Scenario
        The scenario that was run.
    summary : dict
        The summary written to ``summary.json``.
    cert, cert_true : Certificate
        Held-out certificates over the box and at the true parameter.
    robust : RobustCertificate
        Sampled robust rate of Proposition 1.
    training_log : dict
        Rounds, seconds, points, settings and status of the training.
    network : MetricNetwork
        Architecture.
    counts, robust_counts : dict
        Held-out grid sizes of the certificate and of the robust check.
    loop : ClosedLoopResult
        The run with the estimator on.
    analysis : RunAnalysis
        Figures of merit computed from the runs (:mod:`ccm_casadi.report`).
    common : dict or None
        Common-metric results (``result``, ``sweep``, ``certificate``,
        ``affine``, ``affine_certificate``).
    has_heat : bool
        Whether ``rate_heatmap.png`` was drawn.
    has_common_loop : bool
        Whether the common metric's closed loop ran.
    c_export : dict or None
        C export information and benchmark.
    timings : dict
        Wall time of each stage in seconds.
    """

    scenario: object
    summary: dict
    cert: object
    cert_true: object
    robust: object
    training_log: dict
    network: object
    counts: dict
    robust_counts: dict
    loop: object
    analysis: object
    common: dict | None
    has_heat: bool
    has_common_loop: bool
    c_export: dict | None
    timings: dict


#: The Parameters and Returns sections of the functions of a :class:`ReportContext`.
_CTX_DOC = """

Parameters
----------
ctx : ReportContext
    The run.

Returns
-------
{returns}
"""


def _takes_ctx(returns: str):
    """Decorator appending the ``ctx`` Parameters and a ``returns`` Returns section."""
    def document(func):
        func.__doc__ = inspect.cleandoc(func.__doc__) + _CTX_DOC.format(returns=returns)
        return func
    return document


#: A section function: ``ctx`` in, Markdown lines out.
_section = _takes_ctx("list of str")

def _fmt(v, spec=".4f"):
    if v is None:
        return "—"
    if isinstance(v, float) and not np.isfinite(v):
        return "—"
    return format(v, spec)


def _list(v, digits):
    return np.round(np.asarray(v, float), digits).tolist()


@_takes_ctx("str")
def render(ctx: ReportContext) -> str:
    """The whole ``report.md``."""
    lines = []
    for section in (header, training, verified_certificate, sampled_check, common_baseline,
                    common_comparison, online, noise, lemma, loop_table, c_export):
        lines.extend(section(ctx))
    return "\n".join(lines) + "\n"


@_section
def header(ctx: ReportContext) -> list:
    """Title, provenance and the wall time of each stage."""
    scenario, s = ctx.scenario, ctx.summary
    v = s["versions"]
    seed = (f"seeds {scenario.seeds}, seed {ctx.training_log['seed']} kept"
            if scenario.seeds and "seed" in ctx.training_log else f"seed {scenario.seed}")
    L = [f"# Scenario `{scenario.name}` — adaptive contraction-based control of "
         f"`{scenario.model.name}`\n",
         f"Produced by `{s['command']}` ({seed}) with ccm_casadi "
         f"{v['ccm_casadi']}, Python {v['python']}, CasADi {v['casadi']}, NumPy {v['numpy']}, "
         f"CVXPY {v['cvxpy']}, Clarabel {v['clarabel']} on {v['platform']}. Every number and "
         "figure below comes from that run; `summary.json` holds them in machine-readable "
         "form.\n",
         "## Wall time of each stage\n", "| stage | seconds |\n|---|---|"]
    L += [f"| {k.removesuffix('_s').replace('_', ' ')} | {t:.1f} |" for k, t in ctx.timings.items()]
    L.append("")
    return L


@_section
def training(ctx: ReportContext) -> list:
    """The network, how it was trained and the table of refinement rounds."""
    model, tlog, network = ctx.scenario.model, ctx.training_log, ctx.network
    st = tlog["settings"]
    solve = _HESSIAN_TEXT.get(st.get("hessian"), "IPOPT")
    reused = (" (reused from the saved pair of a previous run with the same key)"
              if tlog.get("reused") else "")
    relaxed = (f" and at β_ℓ + {st['beta_margin']} on cross-parameter points"
               if st.get("beta_relaxed") is not None else "")
    L = ["## Offline: training and certificate\n",
         f"Network: inputs normalised `(x, r)`, hidden layers {network.hidden_layers} (tanh), "
         f"{network.n_weights} weights, `M = {network.m_floor} I + L Lᵀ`. Trained by {solve} "
         f"on the hinge `max(0, 2ε − λ_min(Ω))`, ε = {st['epsilon']} (a solve ends once "
         f"every training point has `λ_min(Ω) ≥ ε`), at β + "
         f"{st['beta_margin']} on nominal points{relaxed}; initial grid "
         f"{st['x_count']}^{model.n} states × {st['u_count']}^{model.m} inputs × "
         f"{st['r_count']}^{model.l} parameters{reused}. Transitions whose successor leaves "
         "the state box are outside the problem (the plant is operated inside its state "
         f"constraints): {tlog['dropped']} of the initial grid points were dropped for that.\n",
         "| round | points | IPOPT iterations | loss | training points satisfied | "
         "check violations | worst check margin | added | seconds | status |",
         "|---|---|---|---|---|---|---|---|---|---|"]
    for r in tlog["rounds"]:
        L.append(f"| {r['round']} | {r['points']} | {r['iterations']} | {r['loss']:.2e} | "
                 f"{100 * r['fraction_satisfied']:.2f}% | {r['violations']}/{r['check_points']}"
                 f" | {r['worst_check_rate']:+.4f} | {r['added']} | {r['seconds']:.1f} | "
                 f"{r['status']} |")
    end = "ended with a clean check" if tlog["converged"] else "ran out of its round budget"
    L.append(f"\nTotal training time {tlog['seconds']:.1f} s; the refinement {end}.\n")
    return L + _verifier_rounds(tlog, st.get("beta")) + _candidates(tlog)


def _verifier_rounds(tlog: dict, beta: float) -> list:
    """The verifier's answers during training (none in a log written before it was asked)."""
    asked = tlog.get("verifier") or []
    if not asked:
        return []
    L = [f"Each time the refinement ended clean, training asked the verifier whether β = {beta} "
         "is proved over the continuous nominal domain (branch and bound with that target); "
         "where it was not, the centres of the lowest unproved boxes joined the training set "
         "at the rate their boxes lack, and the rounds went on.\n",
         "| after round | proved | verified bound | worst rate seen | boxes | points added | "
         "seconds |", "|---|---|---|---|---|---|---|"]
    for a in asked:
        L.append(f"| {a['round']} | {'yes' if a['proved'] else 'no'} | "
                 f"{lower_text(a['verified_beta'])} | {upper_text(a['falsified_worst'])} | "
                 f"{a['boxes']} | {a['added']} | {a['seconds']:.0f} |")
    return L + [""]


def _candidates(tlog: dict) -> list:
    """The candidate seeds' table, when the run trained several (``[design] seeds``)."""
    if not tlog.get("candidates"):
        return []
    asked = any("proved" in c for c in tlog["candidates"])     # logs since the verifier was
    L = [f"The run trained {len(tlog['candidates'])} candidate pairs, one per seed of "
         "`[design] seeds`, and kept the one whose worst rate found by the falsifier on the "
         "continuous nominal domain is highest (that rate bounds what any verifier can "
         + ("prove), among those whose design rate the verifier proved when their training "
            "stopped" if asked else "prove")
         + f": seed **{tlog['seed']}**, whose rounds are the table above. Falsified rates "
         "are sampled (upper bounds of the true minima).\n",
         "| seed | rounds | converged | " + ("β proved in training | " if asked else "")
         + "worst nominal rate found | worst robust rate found | seconds (training and search) |",
         "|---|---|---|" + ("---|" if asked else "") + "---|---|---|"]
    for c in tlog["candidates"]:
        proved = (f"{'yes' if c.get('proved') else 'no'} | " if asked else "")
        L.append(f"| {c['seed']} | {c['rounds']} | {'yes' if c['converged'] else 'no'} | "
                 f"{proved}{upper_text(c['falsified_nominal'])} | "
                 f"{upper_text(c['falsified_robust'])} | {c['seconds']:.0f} |")
    return L + [""]


def _point_text(p: dict) -> str:
    return ", ".join(f"{k} = {np.round(np.asarray(v, float), 4).tolist()}" for k, v in p.items())


def _verdict(verified: float, worst: float, target: float, what: str) -> str:
    """One sentence: is ``target`` proved, refuted at a point, or open?"""
    if verified >= target:
        return f"{what} = {target} is **proved** over the whole continuous domain."
    if worst < target:
        return (f"{what} = {target} does **not** hold: a domain point has rate {worst:.4f}; "
                f"the largest rate proved is {lower_text(verified)}.")
    return (f"{what} = {target} is neither proved nor refuted within the budget: proved "
            f"{lower_text(verified)}, worst point found {upper_text(worst)}.")


@_section
def verified_certificate(ctx: ReportContext) -> list:
    """Markdown of the verified certificate (or a plain statement that there is none)."""
    scenario, s = ctx.scenario, ctx.summary
    c = s.get("certificate")
    lines = ["### Verified certificate over the continuous domain\n"]
    if c is None:
        lines.append("This run did not verify (`--no-verify`): there is **no certified rate**; "
                     "every rate below is a value at sampled points.\n")
        return lines
    lines.append(
        "Branch and bound over boxes of `(x, u, r)` with `x+ ∈ X` (nominal) and of "
        "`(x, u, r, r̂)` (robust, Proposition 1), each box bounded rigorously by affine "
        "arithmetic through the plant's and the network's CasADi graphs with outward rounding "
        f"(`ccm_casadi/verify.py` says why each step is sound), on {c.get('workers')} Dask "
        "workers. The worst point is the lowest rate at a concrete domain point, from the box "
        "centres and a multi-start IPOPT falsifier: a *sampled* upper bound of the minimum. "
        "Proved bounds are written rounded down, worst points and gaps rounded up."
        + (" These figures (and their seconds) were computed by an earlier run with the same "
           "metric, plant and budgets and reused from its `verification.json`."
           if c.get("reused") else "") + "\n")
    lines.append("| domain | verified β (sound lower bound) | worst point found (sampled) | "
                 "gap | boxes | boxes/s | seconds | stopped |")
    lines.append("|---|---|---|---|---|---|---|---|")
    for name, label in (("nominal", "nominal (r̂ = r)"), ("robust", "robust (r̂ ≠ r)")):
        d = c.get(name)
        if d is None:
            continue
        point = c.get("falsified_point" if name == "nominal" else "falsified_point_relaxed", {})
        lines.append(f"| {label} | **{lower_text(d['verified_beta'])}** | "
                     f"{upper_text(d['falsified_worst'])} at "
                     f"{_point_text(point)} | {upper_text(d['gap'])} | {d['boxes']} | "
                     f"{_fmt(d.get('boxes_per_second'), '.0f')} | {d['seconds']:.0f} | "
                     f"{d['stopped']} |")
    verdict = _verdict(c["verified_beta"], c["falsified_worst"], scenario.beta,
                       "The designed rate β")
    if "verified_beta_relaxed" in c:
        verdict += " " + _verdict(c["verified_beta_relaxed"], c["falsified_worst_relaxed"],
                                  scenario.beta_relaxed, "The robust rate β_ℓ")
    if not c.get("consistent", True):
        verdict += (" **A falsified point lies below a verified bound: the verifier is wrong "
                    "somewhere; do not trust these figures.**")
    lines += ["", verdict]
    for name, label in (("common_metric", "constant common metric"),
                        ("affine_metric", "common metric affine in the state")):
        cm = c.get(name)
        if cm is not None:
            lines += ["", _common_verified(label, cm, c["verified_beta"])]
    lines.append("\n")
    return lines


def _common_verified(label: str, cm: dict, pair_beta: float) -> str:
    """One common metric's verified rate, compared with the pair's only where one proves.

    A bound ``≤ 0`` proves no contraction, so two of them are not compared.
    """
    vb = cm["verified_beta"]
    text = (f"The {label}, verified by the same verifier: "
            + (f"proved {lower_text(vb)}" if np.isfinite(vb) else "nothing proved")
            + f", worst point found {upper_text(cm['falsified_worst'])} ({cm['boxes']} boxes).")
    if not max(vb, pair_beta) > 0:
        return text + (" Neither this bound nor the learned pair's "
                       f"({lower_text(pair_beta)}) is positive: neither proves contraction, so "
                       "they are not compared.")
    if vb > pair_beta:
        return text + (f" Its proved rate is **higher** than the learned pair's "
                       f"({lower_text(pair_beta)}).")
    if pair_beta > cm["falsified_worst"]:
        return text + (" The learned pair's proved rate is above this metric's worst "
                       "point: the pair provably beats it.")
    return text




@_section
def sampled_check(ctx: ReportContext) -> list:
    """The held-out grid check, its failures, the sampled robust rate and the rate map."""
    scenario, s, cert, robust = ctx.scenario, ctx.summary, ctx.cert, ctx.robust
    model, counts, st = scenario.model, ctx.counts, ctx.training_log["settings"]
    rc, wp = ctx.robust_counts, cert.worst_point
    L = [f"**Sampled check** on a held-out grid never used in training: {counts['x']}^{model.n} "
         f"states × {counts['u']}^{model.m} inputs × {counts['r']}^{model.l} parameters "
         f"(against {st['x_count']}, {st['u_count']} and {st['r_count']} per direction in "
         "training; the held-out axes share no interior node with the training axes), "
         f"{cert.points} transitions checked ({cert.excluded} left out because the successor "
         "leaves the state box). The condition is `λ_max(Φᵀ M(x+) Φ − (1−β) M(x)) < 0` with "
         "`Φ = A + B K`. These are rates at grid points (sampled), not a certificate: the "
         "verified figures are above.\n",
         "| quantity | value |\n|---|---|", f"| designed β | {scenario.beta} |",
         f"| held-out points holding at β | {cert.held}/{cert.points} "
         f"({100 * cert.fraction:.3f}%) |",
         f"| worst rate over the held-out grid (sampled) | {cert.worst_rate:.4f} at x = "
         f"{_list(wp['x'], 3)}, u = {_list(wp['u'], 3)}, r = {_list(wp['r'], 3)} |",
         f"| worst rate at the true parameter (sampled) | {ctx.cert_true.worst_rate:.4f} |",
         f"| rate used by the run (envelopes; the verified β, capped at the design) | "
         f"{s['beta_run']:.4f} |",
         f"| robust rate β_ℓ (Proposition 1, sampled), {rc['r']}^{model.l} × {rc['r']}^{model.l}"
         f" (r̂, r) pairs, {robust.points} points | {robust.beta_robust:.4f} (designed β_ℓ = "
         f"{scenario.beta_relaxed}) |", ""]
    if cert.fraction < 1:
        L += _failures(scenario, cert)
    if scenario.beta_relaxed is not None and robust.beta_robust < scenario.beta_relaxed:
        w = robust.worst_point
        L.append(f"The sampled robust rate {robust.beta_robust:.4f} falls short of the designed "
                 f"β_ℓ = {scenario.beta_relaxed}; worst pair r̂ = {_list(w['r_hat'], 3)}, r = "
                 f"{_list(w['r'], 3)}, x = {_list(w['x'], 3)}.\n")
    if ctx.has_heat:
        rates = ctx.analysis.rate_map.rates
        L += ["![worst sampled rate per parameter](rate_heatmap.png)\n",
              "Worst sampled rate over held-out states and inputs for each parameter value "
              f"(range {rates.min():.4f} – {rates.max():.4f}).\n"]
    return L


def _failures(scenario, cert) -> list:
    model = scenario.model
    L = [f"The designed β = {scenario.beta} does **not** hold everywhere: "
         f"{cert.points - cert.held} held-out points fail. The worst (x, u, r):\n", "```"]
    L += ["  ".join(f"{v:8.4f}" for v in row) for row in cert.failures[:8]]
    L.append("```")
    names = model.state_names + model.input_names + model.parameter_names
    fails = cert.failures
    L.append("The failing points (up to 50 worst) span: " + "; ".join(
        f"{nm.split(' ')[0]} ∈ [{fails[:, i].min():.3f}, {fails[:, i].max():.3f}]"
        for i, nm in enumerate(names)) + ".\n")
    return L


def _sweep_rows(scenario, sweep) -> list:
    """Rows of β_SDP(r): its range where a pair exists, and how many values have none."""
    P, k, low = len(sweep.beta), sweep.feasible_count, sweep.beta_low
    lo, hi = sweep.beta_range
    what = (f"β_SDP(r), best constant metric at one parameter value, over {P} values incl. "
            "the corners and the true parameter")
    if k == P:
        value = f"[{lo:.4f}, {hi:.4f}]"
    elif k == 0:
        value = f"below {low:g} at every value: no constant metric reaches β = {low:g}"
    else:
        value = (f"[{lo:.4f}, {hi:.4f}] at the {k} value(s) where a pair exists; below {low:g} "
                 f"at the other {P - k} (no constant metric reaches β = {low:g} there)")
    if k and np.isfinite(sweep.resolution):
        value += f"; bisection lower ends, brackets at most {sweep.resolution:.4f} wide"
    i_true = int(np.argmin(np.linalg.norm(sweep.R - scenario.true_parameter, axis=1)))
    b_true = sweep.beta[i_true]
    at_true = (f"{b_true:.4f}" if np.isfinite(b_true)
               else f"below {low:g} (no constant metric reaches β = {low:g})")
    return [f"| {what} | {value} |", f"| β_SDP at the true parameter | {at_true} |"]


@_section
def common_baseline(ctx: ReportContext) -> list:
    """The common-metric SDP: its rate, re-check, the β_SDP(r) sweep and the SDP's size."""
    if ctx.common is None:
        return []
    common, cert = ctx.common, ctx.cert
    res, sweep, ccert = common["result"], common["sweep"], common["certificate"]
    cm = ctx.summary["common_metric"]
    solver = str(res.settings.solver).capitalize()
    beta = (f"{res.beta:.4f}" if res.feasible
            else f"none (no pair at β = {res.settings.beta_low:g})")
    L = [f"## Baseline: one common metric for the whole box (CVXPY + {solver})\n",
         f"{res.message}\n", "| quantity | value |\n|---|---|",
         f"| β_common (constant W = M⁻¹, constant Y = K W, bisection; the LMIs hold at a "
         f"lattice of states, so sampled in x) | {beta} |"]
    if ccert is not None:
        L.append(f"| β_common re-checked on the same held-out grid | {ccert.held}/{ccert.points}"
                 f" hold, worst rate {ccert.worst_rate:.4f} |")
    L += _sweep_rows(ctx.scenario, sweep)
    L += [f"| learned pair: worst rate on the held-out grid (sampled) at the true parameter / "
          f"over the whole box | {ctx.cert_true.worst_rate:.4f} / {cert.worst_rate:.4f} |",
          f"| sampled rate ratio (worst rate on the held-out grid over the whole box: the "
          f"learned pair's / the common metric's) | {_fmt(cm['sampled_rate_ratio'], '.3f')} |"]
    if cm.get("verified_rate_ratio") is not None:
        L.append(f"| **proved rate ratio** (of the two metrics' minimum rates over the "
                 f"continuous nominal domain: at least the learned pair's proved β over the "
                 f"constant common metric's worst point found, at most the pair's worst point "
                 f"found over the common metric's proved β) | **≥ "
                 f"{_floor3(cm['verified_rate_ratio'])}** (≤ "
                 f"{_ceil3(cm['verified_rate_ratio_upper'])}) |")
    aff, acert = common.get("affine"), common.get("affine_certificate")
    if aff is not None and aff.feasible and acert is not None:
        L.append(f"| common W(x), Y(x) affine in the state (κ = {aff.kappa:g}): SDP β / held-out"
                 f" worst rate / held-out fraction at its β | {aff.beta:.4f} / "
                 f"{acert.worst_rate:.4f} / {100 * acert.fraction:.3f}% |")
    L += [f"| SDP size | {res.n_lmis} LMIs, {res.n_variables} variables, "
          f"{res.n_constraints} constraint rows; {res.bisection_steps} bisection solves in "
          f"{res.solve_seconds:.1f} s; sweep {sweep.solve_seconds:.1f} s |", ""]
    return L


@_section
def common_comparison(ctx: ReportContext) -> list:
    """Both controllers on the scenario, and what the ratios say."""
    if ctx.common is None or not ctx.has_common_loop:
        return []
    cm, unit = ctx.summary["common_metric"], ctx.scenario.model.time_unit
    lm, cmm = cm["learned"], cm["common"]
    L = ["The scenario run with both controllers (same estimator, same reference generator; "
         "the common pair's geodesic is the straight line):\n",
         "![learned vs common metric](comparison.png)\n",
         "| | parameter-dependent metric | common metric | ratio |\n|---|---|---|---|",
         f"| observed per-step ratio d_(k+1)/d_k after the last setpoint change (median) | "
         f"{_fmt(lm['observed_ratio'])} | {_fmt(cmm['observed_ratio'])} | |",
         f"| observed rate 1 − ratio² | {_fmt(lm['observed_rate'])} | "
         f"{_fmt(cmm['observed_rate'])} | **{_fmt(cm['observed_rate_ratio'], '.3f')}** |",
         f"| settling time to 1 % of the setpoint change [{unit}] | "
         f"{_fmt(lm['settling_time'], '.1f')} | {_fmt(cmm['settling_time'], '.1f')} | |",
         f"| integral of absolute error | {lm['iae']:.4f} | {cmm['iae']:.4f} | "
         f"{_fmt(cm['iae_ratio'], '.3f')} |", ""]
    return L + _comparison_remarks(ctx)


def _comparison_remarks(ctx: ReportContext) -> list:
    """Plain sentences on the ratios, each only where its numbers say so."""
    s, cm = ctx.summary, ctx.summary["common_metric"]
    orr, irr = cm.get("observed_rate_ratio"), cm.get("iae_ratio")
    vrr, srr = cm.get("verified_rate_ratio"), cm.get("sampled_rate_ratio")
    L = []
    if orr is not None and orr < 1.1:
        pace = "about as fast as" if orr > 0.9 else "faster than"
        text = (f"**Plainly:** on this scenario the common metric's closed loop converges "
                f"{pace} the parameter-dependent one's (observed rate ratio {orr:.3f}).")
        if vrr is not None and vrr > 1:
            text += (" The parameter-dependent metric's advantage over the *constant* common "
                     "metric here is in what is proved (the ratio of the two minimum rates is "
                     f"provably at least {_floor3(vrr)}), not in the observed convergence.")
        elif srr is not None and srr > 1:
            text += (" The parameter-dependent metric's advantage over the *constant* common "
                     f"metric here is in the sampled rates only (sampled rate ratio {srr:.3f}; "
                     "no proved ratio: a rate is not proved), not in the observed convergence.")
        else:
            text += (" The parameter-dependent metric's sampled rate ratio over the constant "
                     f"common metric is {_fmt(srr, '.3f')} and its proved one "
                     f"{_fmt(vrr, '.3f')}: no advantage either.")
        L.append(text + "\n")
    if irr is not None and irr > 1:
        L.append(f"The learned controller's integral of absolute error is {irr:.2f}× the common "
                 "one's. A larger rate does not imply a smaller error: a contraction rate "
                 "bounds the decay of the metric distance, not the size of the excursion in "
                 "each state (see the comparison figure).\n")
    aff, acert = ctx.common.get("affine"), ctx.common.get("affine_certificate")
    if aff is not None and acert is not None and acert.worst_rate > ctx.cert.worst_rate:
        L.append(f"A common metric that depends on the *state* (affine W(x)) but not on the "
                 f"parameter reaches {acert.worst_rate:.4f} over the whole box on the held-out "
                 f"grid, more than the learned pair's worst held-out rate "
                 f"{ctx.cert.worst_rate:.4f}.\n")
    L += _affine_remark(s.get("certificate") or {})
    ps = s["plant_at_setpoint"]
    if ps["controllability"] < 0.05:
        L.append(f"At the last setpoint the plant's slowest open-loop pole is "
                 f"{ps['slowest']:.3f} per step and the plant is nearly uncontrollable there "
                 f"(smallest/largest singular value of [B, AB, …] = {ps['controllability']:.2g}),"
                 " so both closed loops settle at a pace the plant sets; the observed ratio "
                 "answers how fast the loops actually converge"
                 + (", the proved ratio what each proved rate guarantees over the continuous "
                    "domain" if vrr is not None else "") + ".\n")
    return L


def _affine_remark(block: dict) -> list:
    """Where the state-dependent common metric's worst point found is not below the pair's.

    The paper's common pair is any ``(M, K)`` that works for every ``r``, so a
    metric affine in the state is in its class: when the falsifier finds no
    point of it below the learned pair's worst, the sampled evidence does not
    put the learned pair ahead of it, whatever the constant metric says.
    """
    aff = block.get("affine_metric")
    if not aff or block.get("falsified_worst") is None or aff.get("falsified_worst") is None:
        return []
    mine, theirs = block["falsified_worst"], aff["falsified_worst"]
    if not theirs >= mine:
        return []
    return [f"On the continuous domain the common metric affine in the state has its worst "
            f"point found at {upper_text(theirs)}, not below the learned pair's "
            f"{upper_text(mine)} (both sampled; its proved bound: "
            f"{_proved_text(aff['verified_beta'], aff.get('boxes'))}): the evidence does not "
            "put the learned pair ahead of a common metric that depends on the state.\n"]


def _floor3(v: float) -> str:
    """``v`` rounded down to three decimals (a lower bound stays one)."""
    return f"{math.floor(v * 1000) / 1000:.3f}"


def _ceil3(v: float) -> str:
    """``v`` rounded up to three decimals (an upper bound stays one)."""
    return f"{math.ceil(v * 1000) / 1000:.3f}"


def _proved_text(vb: float, boxes) -> str:
    """A proved bound as written, or that nothing was proved within the budget."""
    if np.isfinite(vb):
        return lower_text(vb)
    return f"nothing proved within {boxes} boxes" if boxes else "nothing proved"


def _eigenvalues(ps) -> str:
    return ", ".join(f"{complex(a, b):.3f}".replace("+0.000j", "").replace("(", "").replace(
        ")", "") for a, b in ps["eigenvalues"])


@_section
def online(ctx: ReportContext) -> list:
    """The closed-loop scenario, the plant at the last setpoint, the notes and the figures."""
    scenario, s = ctx.scenario, ctx.summary
    model, ps, P = scenario.model, s["plant_at_setpoint"], scenario.paper_steps
    near = (" — nearly uncontrollable there, so part of the state settles at the plant's own "
            "pace whatever the controller does" if ps["controllability"] < 0.05 else "")
    L = ["## Online: the closed loop\n",
         f"Plant with the true parameter r = {_list(scenario.true_parameter, 4)}, initial "
         f"estimate {_list(scenario.initial_estimate, 4)}, estimator from step "
         f"{scenario.estimator_start} (horizon {scenario.horizon}), setpoints "
         + ", ".join(f"{list(sp.x)} from step {sp.step}" for sp in scenario.setpoints)
         + f", {scenario.steps} steps of {model.dt} {model.time_unit}.\n",
         f"The left column of the figures shows the first {P} steps ({P * model.dt:g} "
         f"{model.time_unit}), the right the whole run. At the last setpoint the linearised "
         f"plant's eigenvalues are {_eigenvalues(ps)} (slowest modulus {ps['slowest']:.3f} per "
         "step); smallest/largest singular value of the controllability matrix [B, AB, …]: "
         f"{ps['controllability']:.2g}{near}.\n"]
    L += [f"{note}\n" for note in scenario.report_notes]
    L += ["Per-step logs (x, measured y, x*, u*, u, r̂, d_k, d_(k+1)/d_k and the fault flags): "
          "`log_estimator_on.csv`, `log_estimator_off.csv`"
          + (", `log_common_metric.csv`" if ctx.has_common_loop else "") + ".\n",
          "![states](states.png)\n", "![input](input.png)\n", "![estimates](estimates.png)\n",
          "![Riemannian distance](distance.png)\n"]
    return L


@_section
def noise(ctx: ReportContext) -> list:
    """Measurement noise: the tracking bound, the estimate, and the spread over seeds."""
    s = ctx.summary
    if "noise" not in s:
        return []
    nb = s["noise"]
    from2 = ("" if nb["estimate_within_2pct_from_step"] is None
             else f"; within 2 % from step {nb['estimate_within_2pct_from_step']} on")
    L = [f"**Measurement noise**: the estimator and the controller see the state plus Gaussian "
         f"noise of standard deviation {nb['measurement_std']} (seed {nb['noise_seed']}); the "
         f"truth is logged apart. From step {nb['bound_window_start_step']} on, the true state "
         f"stays within **{nb['tracking_bound']:.2e}** (Euclidean) of the true setpoint "
         f"equilibrium, and the estimate within "
         f"{100 * nb['estimate_relative_error_max_in_window']:.2f} % of the true parameter "
         f"({100 * nb['estimate_relative_error_final']:.2f} % at the end{from2}).\n",
         "![noise](noise.png)\n"]
    if nb.get("realisations"):
        L += _realisations(ctx.scenario, nb)
    return L


def _realisations(scenario, nb) -> list:
    rb, cr, fi = nb["realisations"], nb["cramer_rao"], nb.get("full_information")
    names = scenario.model.parameter_names
    seeds = rb["seeds"]
    L = [f"How much of that is this noise realisation: the same loop with {len(seeds)} further "
         f"noise seeds ({seeds[0]}–{seeds[-1]}), and the Cramér–Rao bound of this run's data "
         "(unknowns x₀ and r, inputs as applied, at the truth; no unbiased estimator from these "
         "measurements can do better):\n",
         "| quantity | " + " | ".join(names) + " |", "|---|" + "---|" * len(names),
         "| Cramér–Rao standard deviation | " + " | ".join(
             f"{100 * v:.2f} %" for v in cr["std_relative"]) + " |",
         f"| RMS final error over the {len(seeds)} seeds | " + " | ".join(
             f"{100 * v:.2f} %" for v in rb["rms_relative_error_per_parameter"]) + " |",
         "| this run's final error | " + " | ".join(
             f"{100 * v:.2f} % ({e:.2f} σ)" for v, e in zip(
                 nb["estimate_relative_error_final_per_parameter"], cr["run_error_in_std"],
                 strict=True)) + " |", ""]
    which = (f"Largest final relative error of the {len(names)} parameters" if len(names) > 1
             else "Final relative error")
    text = (f"{which} within 1 % / 2 % / 5 % in {100 * rb['within']['1%']:.0f} % / "
            f"{100 * rb['within']['2%']:.0f} % / {100 * rb['within']['5%']:.0f} % of the seeds "
            f"(median {100 * rb['median_final_relative_error']:.2f} %); estimator fallbacks over "
            f"all seeds: {rb['estimator_failures']}.")
    if fi:
        text += (" The full-information estimate (one output-error fit over the whole run, no "
                 f"window) on this run's data is {_list(fi['estimate'], 6)}, "
                 f"{100 * fi['relative_difference_to_run']:.2f} % from the estimator's final "
                 "estimate" + ("" if fi["success"] else " (IPOPT did not converge)") + ".")
    return L + [text, ""]


@_section
def lemma(ctx: ReportContext) -> list:
    """The Lemma 1 bound along the run with the estimator off, if it was evaluated."""
    s = ctx.summary
    lb = s.get("lemma1_bound")
    if not lb:
        return []
    unmatched = s["plant_at_setpoint"]["unmatched"]
    why = (f"here the parameter moves the successor in directions no input reaches "
           f"({100 * unmatched:.0f} % of ∂x+/∂r is outside the range of B at the last "
           "setpoint), so no such input exists and " if unmatched > 1e-6 else "where that fails, ")
    return ["The distance figure also shows, for the run with the estimator off (a fixed, "
            "wrong estimate), a bound in the manner of the paper's Lemma 1. The lemma's own "
            "form, with ‖g‖‖u* − û*‖, presumes matched uncertainty (an input that makes the same "
            "reference state feasible for the true plant); " + why
            + "the general form is evaluated instead: the reference's model mismatch "
            f"w_k = x*_(k+1) − f(r, x*_k) − g(r, x*_k) û*_k, the verified robust rate β_ℓ ≥ "
            f"{lower_text(lb['beta_robust'])} and α₂ from M over a state grid. It ends at "
            f"{lb['final']:.2e} against a distance of {lb['final_distance']:.2e} and it "
            f"{'holds' if lb['held'] else 'does NOT hold'} at every step"
            + (" (measurement noise is not part of the bound)" if "noise" in s else "") + ".\n"]


@_section
def loop_table(ctx: ReportContext) -> list:
    """Figures of merit of both runs, the time per step and the fallbacks."""
    scenario, s, loop = ctx.scenario, ctx.summary, ctx.loop
    cl, on, off = s["closed_loop"], ctx.analysis.metrics_on, ctx.analysis.metrics_off
    tm, f = s["timing_ms"], s["faults"]
    L = ["| quantity | estimator on | estimator off |\n|---|---|---|",
         f"| final state | {_list(loop.x[-1], 6)} | — |",
         f"| final error to the true setpoint equilibrium | "
         f"{cl['final_error_to_true_setpoint']:.2e} | {cl['estimator_off_final_error']:.2e} |",
         f"| final estimate | {_list(cl['final_estimate'], 6)} | "
         f"{_list(scenario.initial_estimate, 4)} (held) |",
         f"| largest relative estimate error at the end | {cl['estimate_relative_error']:.2e} | |",
         f"| first step with the estimate within 1 % | "
         f"{cl['first_step_estimate_within_1pct']} | |",
         f"| integral of absolute error | {on['iae']:.4f} | {off['iae']:.4f} |",
         f"| settling time to 1 % of the last setpoint change [{scenario.model.time_unit}] | "
         f"{_fmt(on['settling_time'], '.1f')} | {_fmt(off['settling_time'], '.1f')} |", "",
         f"Median time per step: geodesic + control {tm['geodesic_median']:.2f} ms, MHE "
         f"{_fmt(tm['mhe_median'], '.2f')} ms, reference {tm['reference_median']:.2f} ms, "
         f"whole control step {tm['control_step_median']:.2f} ms.\n",
         f"Fallbacks: geodesic {f['geodesic_fallback']}, estimator {f['estimator_failed']}, "
         f"reference {f['reference_failed']}, invalid measurement {f['measurement_invalid']}; "
         f"input saturated at {f['saturated']} steps."]
    L += [f"- {name.replace('_', ' ')} at steps {steps}"
          for name, steps in s["fault_steps"].items() if steps]
    L.append("")
    return L


@_section
def c_export(ctx: ReportContext) -> list:
    """The exported C controller, its agreement with Python and its benchmark."""
    c = ctx.c_export
    if c is None:
        return []
    L = ["## Exported C controller\n",
         f"`c/` holds {', '.join(c['files'])}: plain C99, libm only, entry point "
         "`ccm_control`. Over the run above the C controller reproduces the Python "
         f"controller's input to {c['max_abs_u_difference_on_run']:.1e}.\n"]
    b = c.get("benchmark")
    if b:
        L += ["| controller | median per step | p99 |\n|---|---|---|",
              f"| C, tight C loop | {b['c_step_us_median']:.1f} µs | "
              f"{b.get('c_step_us_p99', float('nan')):.1f} µs |",
              f"| C through ctypes | {b['ctypes_step_us_median']:.1f} µs | |",
              f"| Python/CasADi (IPOPT geodesic) | {b['python_step_ms_median']:.2f} ms | "
              f"{b.get('python_step_ms_p99', float('nan')):.2f} ms |",
              "\nSpeed-up of the C loop over the Python controller, measured in the same run on "
              f"the same random points of the boxes: **{b['speedup']:.0f}×**.\n"]
    elif c.get("benchmark_error"):
        L.append(f"The benchmark failed: {c['benchmark_error']}\n")
    return L
