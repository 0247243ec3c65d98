"""Learning expert parameters from demonstrations (the paper's §Learning objectives; benchmarks.md, "learning").

    python scripts/learning.py                         # the full study: learn-planar and learn-talos
    python scripts/learning.py --quick --out DIR       # CI size (both problems, small), about a minute
    python scripts/learning.py --problems learn-planar --seed 1
    python scripts/learning.py --coverage [--problems P] [--replications A:B]   # the acceptance on disjoint sets
    python scripts/learning.py --data-check            # learn-talos: the demonstrations' own deviation (seconds)
    python scripts/learning.py --sampler-check         # learn-planar: its exact sampler against HMC (2 min)

learn-planar (three goals with unequal masses; goal positions, mixing weights and width unknown), from 50, 200 and
1000 exact demonstrations: pinvi-learn (`pinvi.learning.learn`: warm-started VI updates of a mixture q and Adam
steps on θ with E_p by self-normalised importance sampling with q) against CD-k and persistent CD
(`pinvi.learning.contrastive_divergence`, HMC transitions started at the data), all from the same θ₀ (goals at an
EM fit of the demonstrations' end-effector positions, uniform weights, width 0.15) with the same Adam schedule.
Reported: goal-position errors (goals matched to the true ones), weight and width errors, mode masses (the share of
p's mass within 0.25 of each learned goal, by importance sampling with a mixture fitted afresh to p̃(· | θ̂), 10⁵
draws) and their errors against the true masses, and the held-out log-likelihood of 1000 further exact draws
(log C by importance sampling with 10⁵ draws, standard error given).

learn-talos (the left-gripper mean and width and the balance margin unknown), from 50 and 200 demonstrations of a
long HMC run at the true values: the same three methods (pinvi with expectation="hmc": persistent chains moved by q
and HMC, since in 34-D the importance weights of q degenerate); every learned parameter against the truth in
standard errors (the asymptotic ones of the MLE, √diag(I⁻¹/n) with I = Cov_p[score] at θ̂ from HMC draws of
p(· | θ̂), `pinvi.learning.hmc_draws`; by IS with q for comparison); the held-out log-likelihood
of 1000 further draws against Gaussian mixtures fitted directly to the same demonstrations by EM
(`pinvi.inference.starts.weighted_em`; K ∈ {1, 2, 3, 5} × covariance regularisations, the best on the held-out
set itself, which favours the baseline).

Coverage (`--coverage`, learn-talos, pinvi): are the standard errors calibrated? The same learner and standard
errors on disjoint sets of the held-out draws (8 sets of 50, 3 of 200; the held-out log-likelihood is not computed
there), each a replication of the acceptance "every learned parameter within two standard errors": per parameter the
share of |z| ≤ 2 (0.954 if calibrated) and the mean z² (1); also the learner's Monte-Carlo noise (the spread of θ
over its last 100 iterations, in SE) and z of its last iterate instead of the tail average θ̂. `--replications A:B` runs replications A to B − 1 (processes in parallel share OUT/coverage/, one JSON
file per replication, reused when present); the tables (coverage.csv/.md, coverage-summary.md) and the figure
(coverage.png: z per parameter and replication) are written once all are there. For learn-planar (pinvi) the
same on 5 disjoint sets of 200 of its held-out exact draws, each a replication of the acceptance "every goal within
1 cm and every mode mass within 0.05": the goal errors in SE, and the chance that an efficient estimator meets
"within 1 cm" with these SE (planar-coverage.csv/.md, planar-coverage-summary.md, planar-coverage.png).

Fits (the q of every θ) use `pinvi.solve` with the problem's recipe. The demonstrations are cached in
OUT/data/ (reused when the settings match). Outputs in --out (default results/learning): planar.csv/.md,
talos.csv/.md, summary.md, learning.png (learned against true goals and mode masses), histories per run
(history_<problem>_<method>_n<N>.csv), learned parameters (learned_<problem>_<method>_n<N>.npz, with the
target's description), results.json. Progress lines on stderr.
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

from pinvi.distributions import GaussianMixture, model_from_state, model_state  # noqa: E402
from pinvi.files import atomic_write_text, read_npz, save_npz  # noqa: E402
from pinvi.evaluation.hmc import ess  # noqa: E402
from pinvi.inference.starts import weighted_em  # noqa: E402
from pinvi.learning import (Parameters, contrastive_divergence, held_out_log_likelihood, hmc_draws,  # noqa: E402
                            learn, log_likelihood_ratio, standard_errors)
from pinvi.problems.benchmarks import end_effector  # noqa: E402
from pinvi.problems.learning import (LEARN_PLANAR_SETTINGS, LEARN_TALOS_SETTINGS, MODE_RADIUS,  # noqa: E402
                                     goal_masses, learn_planar, learn_talos, match_goals, planar_demonstrations,
                                     talos_demonstrations)

PROBLEMS = ("learn-planar", "learn-talos")
GOAL_CM, MASS_ERR = 1.0, 0.05             # learn-planar's acceptance at 200 demonstrations (issue 12)
METHODS = ("pinvi", "cd", "pcd")
FULL = dict(
    seed=0, planar_sizes=[50, 200, 1000], talos_sizes=[50, 200], held_out=1000, pool=1_000_000, n_is=100_000,
    planar_q={}, talos_q={}, planar_truth_q=dict(components=256, evaluations=1_000_000),
    planar_learn=LEARN_PLANAR_SETTINGS, talos_learn=LEARN_TALOS_SETTINGS,     # the problems' own (info["learning"])
    talos_se=dict(chains=128, draws=300, warmup=100, n_leapfrog=16, metric=10_000),
    cd=dict(k=1, n_leapfrog=5, tune=200), hmc=dict(chains=32, n_leapfrog=16, warmup=500, pilot=1000, draws=4000),
    gmm_components=[1, 2, 3, 5], gmm_reg=[1e-4, 1e-3, 1e-2, 3e-2, 1e-1], coverage={50: 8, 200: 3},
    planar_coverage={200: 5}, sampler_check=dict(chains=64, draws=3000, warmup=300, n_leapfrog=12))
QUICK = dict(
    seed=0, planar_sizes=[50], talos_sizes=[50], held_out=200, pool=10_000, n_is=5_000,
    planar_q=dict(components=16, evaluations=25_000, starts=128, climb_steps=40),
    planar_truth_q=dict(components=16, evaluations=25_000, starts=128, climb_steps=40),
    talos_q=dict(components=8, steps=30),
    planar_learn=dict(iterations=30, lr=0.05, samples=1000, q_steps=2, refit_steps=20, refit_ess=0.05,
                      refresh_every=20),
    talos_learn=dict(iterations=10, lr=0.05, q_steps=1, expectation="hmc", chains=8, hmc_steps=1, n_leapfrog=4,
                     burn_in=5, rewhiten_every=5),
    talos_se=dict(chains=8, draws=20, warmup=20, n_leapfrog=4, metric=500),
    cd=dict(k=1, n_leapfrog=5, tune=60), hmc=dict(chains=8, n_leapfrog=8, warmup=40, pilot=20, draws=40, extend=0, thin=1),
    gmm_components=[1, 2], gmm_reg=[1e-3, 1e-2], coverage={20: 2},
    planar_coverage={20: 2}, sampler_check=dict(chains=8, draws=50, warmup=20, n_leapfrog=6))


def parser():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="CI size: both problems, small settings")
    ap.add_argument("--out", default=None, help="output folder (default results/learning)")
    ap.add_argument("--seed", "--seeds", type=int, default=None, dest="seed", help="the study's seed (default 0)")
    ap.add_argument("--problems", nargs="+", choices=PROBLEMS, default=list(PROBLEMS))
    ap.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    ap.add_argument("--verbose", action="store_true", help="the fits' and learners' progress lines")
    ap.add_argument("--coverage", action="store_true",
                    help="the coverage study of each problem in --problems on disjoint sets of its held-out draws")
    ap.add_argument("--data-check", action="store_true",
                    help="learn-talos only: how unusual the cached demonstrations are under the truth (no learner)")
    ap.add_argument("--sampler-check", action="store_true",
                    help="learn-planar only: the cached exact demonstrations against HMC within each mode")
    ap.add_argument("--replications", default=None, metavar="A:B",
                    help="with --coverage: run replications A to B − 1 only (default all)")
    return ap


def log(msg):
    C.log(f"[learning] {msg}")


# ------------------------------------------------------------------------------------------ the demonstrations
def cached(path, settings, make, required=()):
    """The arrays of `path` if it was made with the same settings and holds the `required` keys, else make() ->
    dict of arrays, saved there."""
    key = json.dumps(settings, sort_keys=True)
    if path.is_file():
        try:
            data = read_npz(path, required=("settings",))
            if str(data["settings"]) == key and all(k in data for k in required):
                log(f"demonstrations from the cache {path}")
                return data
        except ValueError:
            pass
    data = make()
    data["settings"] = np.array(key)
    save_npz(path, data)
    return read_npz(path)


def fit(problem, seed, overrides, label, verbose):
    """q fitted to p̃ at the experts' current θ (`_common.fit`: `pinvi.solve` with the recipe and overrides)."""
    res = C.fit(problem, label=f"learning: {label}", verbose=verbose, seed=seed, **overrides)
    return res.model, res


def planar_data(problem, cfg, out, verbose):
    n_train = max(cfg["planar_sizes"])
    settings = {"n_train": n_train, "held_out": cfg["held_out"], "pool": cfg["pool"], "seed": cfg["seed"],
                "q": cfg["planar_truth_q"], "sampler": "rejection with a rising envelope"}

    def make():
        t = time.perf_counter()
        q, _ = fit(problem, cfg["seed"], cfg["planar_truth_q"], "learn-planar truth", verbose)
        X, labels, rep = planar_demonstrations(problem, n_train + cfg["held_out"], q, seed=cfg["seed"],
                                               pool=cfg["pool"])
        log(f"learn-planar: {len(X)} exact draws in {time.perf_counter() - t:.1f} s; masses "
            f"{np.round(rep['masses'], 4)} ± {np.round(rep['masses_stderr'], 4)}, acceptance "
            f"{np.round(rep['acceptance'], 4)}, envelope violations {rep['violations']}")
        return {"X": X, "labels": labels, "masses": rep["masses"], "masses_stderr": rep["masses_stderr"],
                "acceptance": rep["acceptance"], "violations": rep["violations"], "draws": np.array(rep["draws"]),
                "envelope_rise": rep["envelope_rise"], "log_envelope": rep["log_envelope"],
                "pool_ess": np.array(rep["pool_ess"]), "outside": np.array(rep["outside"]),
                "counts": rep["counts"], "seconds": np.array(time.perf_counter() - t), **model_state(q, "q/")}
    return cached(out / "data" / "learn-planar.npz", settings, make, required=("log_envelope", "q/family"))


def talos_data(problem, cfg, out, verbose):
    n_train = max(cfg["talos_sizes"])
    settings = {"n_train": n_train, "held_out": cfg["held_out"], "seed": cfg["seed"], "hmc": cfg["hmc"],
                "q": cfg["talos_q"]}

    def make():
        t = time.perf_counter()
        q, _ = fit(problem, cfg["seed"], cfg["talos_q"], "learn-talos truth", verbose)
        X, rep = talos_demonstrations(problem, n_train + cfg["held_out"], q, seed=cfg["seed"], **cfg["hmc"])
        log(f"learn-talos: {len(X)} HMC draws in {time.perf_counter() - t:.1f} s; R̂ {rep['max_rhat']:.4f}, "
            f"min ESS {rep['min_ess']:.0f}, thinned by {rep['thin']}, {rep['evaluations']} evaluations")
        return {"X": X, **{k: np.array(v) for k, v in rep.items()}, "seconds_total": np.array(time.perf_counter() - t)}
    return cached(out / "data" / "learn-talos.npz", settings, make)


def parse_args(argv):
    args = parser().parse_args(argv)
    cfg = dict(QUICK if args.quick else FULL)
    if args.seed is not None:
        cfg["seed"] = args.seed
    out = Path(args.out or "results/learning")
    return args, cfg, out


# ------------------------------------------------------------------------------------------ the methods
def run_method(method, problem, X, theta0, cfg, learn_cfg, seed, verbose, out, tag):
    """Learn θ from X with one method from θ₀; returns the LearnResult (θ̂ left in the problem's target)."""
    target = problem.target
    params = Parameters(target, problem.info["parameters"])
    params.set(theta0)
    common = dict(iterations=learn_cfg["iterations"], lr=learn_cfg["lr"], seed=seed, progress=verbose,
                  label=f"[{tag}]")
    t = time.perf_counter()
    if method == "pinvi":
        q0, r0 = fit(problem, seed, cfg["q"], f"{tag} θ₀", verbose)
        every = learn_cfg.get("refresh_every")

        def refresh(t, it):
            qf, rf = fit(problem, seed, cfg["q"], f"{tag} refresh at iteration {it}", verbose)
            return qf, rf.evaluations
        options = {k: v for k, v in learn_cfg.items() if k not in ("iterations", "lr", "refresh_every")}
        res = learn(target, X, params, q0, rule=problem.recipe.rule, refresh=refresh if every else None,
                    refresh_every=every, **options, **common)
        res.evaluations += r0.evaluations
    else:
        res = contrastive_divergence(target, X, params, k=cfg["cd"]["k"], persistent=method == "pcd",
                                     n_leapfrog=cfg["cd"]["n_leapfrog"], tune=cfg["cd"]["tune"], **common)
    res.seconds = time.perf_counter() - t
    h = res.history
    log(f"{tag}: {res.iterations} iterations in {res.seconds:.1f} s, {res.evaluations} evaluations"
        + (f", final ESS {h['ess'][-1]:.0f} of {learn_cfg['samples']}, refits {h['refits'][-1]:.0f}"
           if method == "pinvi" and res.chains is None else
           f", HMC acceptance {np.nanmean(h['accept']):.2f}"
           + (f", q-move acceptance {np.nanmean(h['q_accept']):.3f}" if res.chains is not None else ""))
        + (f" ({res.stopped})" if res.stopped else ""))
    res.save_history(out / f"history_{tag}.csv")
    res.save(out / f"learned_{tag}.npz", metadata={"seed": seed, "n_data": len(X)})
    return res


# ------------------------------------------------------------------------------------------ learn-planar
def planar_estimate(problem, res, counts, true_masses, cfg, tag, verbose):
    """θ̂ of a learn-planar run against the truth: goal errors (the learned goals matched to the true ones) with
    their SE s/√n_j (counts: the demonstrations per mode), weights, width, and the mode masses of p(· | θ̂) by
    importance sampling with a mixture fitted afresh to p̃(· | θ̂). Returns (columns, goals, masses, that mixture)."""
    truth = problem.info["truth"]
    th = res.values
    perm = match_goals(th["goal.means"], truth["goal.means"])
    g, w = th["goal.means"][perm], th["goal.weights"][perm]
    q_hat, _ = fit(problem, cfg["seed"], cfg["planar_q"], f"{tag} θ̂", verbose)
    m = goal_masses(problem.target, q_hat, g, n=cfg["n_is"], rng=np.random.default_rng([cfg["seed"], 12]))
    diff = g - truth["goal.means"]
    err = np.linalg.norm(diff, axis=1)
    se_goal = float(truth["goal.std"]) / np.sqrt(np.maximum(counts, 1))
    est = {**{f"goal{j}_err_cm": 100 * err[j] for j in range(3)},
           **{f"goal{j}_se_cm": 100 * se_goal[j] for j in range(3)},
           **{f"z goal{j} {a}": diff[j, i] / se_goal[j] for j in range(3) for i, a in enumerate("xy")},
           "goal_err_max_cm": 100 * float(err.max()),
           **{f"w{j}": w[j] for j in range(3)}, "weight_err_max": float(np.max(np.abs(w - truth["goal.weights"]))),
           "std": float(th["goal.std"]), "std_err": abs(float(th["goal.std"]) - float(truth["goal.std"])),
           **{f"mass{j}": m["masses"][j] for j in range(3)}, **{f"mass{j}_se": m["stderr"][j] for j in range(3)},
           "mass_err_max": float(np.max(np.abs(m["masses"] - true_masses))),
           **{f"count{j}": int(counts[j]) for j in range(3)}}
    log(f"{tag}: goal errors {np.round(100 * err, 2)} cm (SE {np.round(100 * se_goal, 2)}), weights "
        f"{np.round(w, 3)}, std {float(th['goal.std']):.4f}, masses {np.round(m['masses'], 3)} (true "
        f"{np.round(true_masses, 3)})")
    return est, g, m["masses"], q_hat


def planar_study(cfg, methods, out, verbose):
    problem = learn_planar()
    target = problem.target
    truth = problem.info["truth"]
    data = planar_data(problem, cfg, out, verbose)
    X_all = data["X"]
    n_train = max(cfg["planar_sizes"])
    X_train, X_test = X_all[:n_train], X_all[n_train:]
    true_masses = np.asarray(data["masses"], float)
    params = Parameters(target, problem.info["parameters"])
    params.set(truth)
    q_true, _ = fit(problem, cfg["seed"], cfg["planar_q"], "learn-planar truth", verbose)
    rng = np.random.default_rng([cfg["seed"], 11])
    ll_true = held_out_log_likelihood(target, X_test, q_true, n=cfg["n_is"], rng=rng)
    rows = [{"problem": "learn-planar", "method": "truth", "n": "", "goal_err_max_cm": 0.0, "weight_err_max": 0.0,
             "std": float(truth["goal.std"]), **{f"mass{j}": true_masses[j] for j in range(3)},
             **{f"mass{j}_se": float(data["masses_stderr"][j]) for j in range(3)}, "mass_err_max": 0.0,
             "heldout_ll": ll_true["mean"], "heldout_ll_se": ll_true["log_z_stderr"], "ess": ll_true["ess"]}]
    figure = {"truth": (truth["goal.means"], true_masses), "runs": {}}
    for n in cfg["planar_sizes"]:
        X = X_train[:n]
        theta0 = problem.info["initial"](problem, X)
        counts = np.bincount(np.asarray(data["labels"][:n], int), minlength=3)
        for method in methods:
            tag = f"learn-planar_{method}_n{n}"
            res = run_method(method, problem, X, theta0, {**cfg, "q": cfg["planar_q"]}, cfg["planar_learn"],
                             cfg["seed"], verbose, out, tag)
            est, g, masses, q_hat = planar_estimate(problem, res, counts, true_masses, cfg, tag, verbose)
            ll = held_out_log_likelihood(target, X_test, q_hat, n=cfg["n_is"],
                                         rng=np.random.default_rng([cfg["seed"], 13]))
            row = {"problem": "learn-planar", "method": method if method == "pinvi" else
                   (f"cd-{cfg['cd']['k']}" if method == "cd" else "pcd"), "n": n, **est,
                   "heldout_ll": ll["mean"], "heldout_ll_se": ll["log_z_stderr"], "ess": ll["ess"],
                   "iterations": res.iterations, "evaluations": res.evaluations, "seconds": res.seconds,
                   "status": res.status}
            rows.append(row)
            figure["runs"][(n, row["method"])] = (g, masses)
            log(f"{tag}: held-out log-lik {ll['mean']:.3f} ± {ll['log_z_stderr']:.3f} (truth {ll_true['mean']:.3f})")
    params.set(truth)
    return rows, figure, data, ll_true


# ------------------------------------------------------------------------------------------ learn-talos
def direct_mixture(X, X_test, components, regs, seed):
    """Gaussian mixtures fitted by EM to X (K × regularisation grid); the best held-out average log-likelihood and
    its settings (the choice made on the held-out set: favourable to this baseline)."""
    best = None
    scale = np.var(X, axis=0).mean()
    for K in components:
        if K > len(X) // 2:
            continue
        for reg in regs:
            pi, mu, cov = weighted_em(X, np.ones(len(X)), K, seed=seed, reg=reg * scale)
            gm = GaussianMixture(mu, chol=np.linalg.cholesky(cov), weights=pi)
            lp = gm.log_prob(X_test)
            v = float(np.mean(lp))
            if best is None or v > best["heldout_ll"]:
                best = {"heldout_ll": v, "heldout_ll_se": float(np.std(lp, ddof=1) / np.sqrt(len(lp))),
                        "components": K, "reg": reg, "train_ll": float(np.mean(gm.log_prob(X)))}
    return best


def _nanmean(v):
    v = np.asarray(v, float)
    return float(np.mean(v[np.isfinite(v)])) if np.any(np.isfinite(v)) else float("nan")


def talos_draws(problem, res, q_hat, cfg, rng, seed):
    """HMC draws of p(· | the target's current θ) with the study's settings (`pinvi.learning.hmc_draws`): chains
    started at the learned chains (or draws of q_hat for a method without them), whitened by draws of q_hat."""
    sc = cfg["talos_se"]
    x0 = res.chains if res.chains is not None else q_hat.sample(sc["chains"], rng)
    return hmc_draws(problem.target, x0, sc["draws"], n_warmup=sc["warmup"], metric=q_hat.sample(sc["metric"], rng),
                     n_leapfrog=sc["n_leapfrog"], seed=seed)


def talos_standard_errors(problem, params, q_hat, res, n, cfg):
    """The asymptotic SE of θ̂ from HMC draws of p(· | θ̂) (`pinvi.learning.hmc_draws`: chains started at the learned
    chains, or at draws of q_hat for a method without them, whitened by q_hat's draws), and, for comparison, by IS
    with q_hat (biased where q_hat under-covers p). Returns (se, its ESS, se by IS, {accept, seconds, se_free: the
    SE of the free coordinates (log of the widths) from the same draws})."""
    t = time.perf_counter()
    draws, hres = talos_draws(problem, res, q_hat, cfg, np.random.default_rng([cfg["seed"], 22]), [cfg["seed"], 24])
    se, ess_se = standard_errors(params, n_data=n, draws=draws)
    se_free, _ = standard_errors(params, n_data=n, draws=draws, free=True)
    se_is, _ = standard_errors(params, q_hat, n, n=cfg["n_is"] // 5, rng=np.random.default_rng([cfg["seed"], 22]))
    return se, ess_se, se_is, {"accept": float(np.mean(hres.accept_stat)), "seconds": time.perf_counter() - t,
                               "se_free": se_free}


def free_z(params, est, true_flat, se_free):
    """z in the free coordinates: (φ̂ − φ)/SE(φ̂), φ = log θ for a width (the same as z for a real entry)."""
    return (params.flat(params.free(params.unflat(est))) - params.flat(params.free(params.unflat(true_flat)))) / se_free


def talos_likelihood_ratios(problem, params, est, true_flat, res, q_hat, X, cfg):
    """Per parameter entry j, the signed root of the likelihood-ratio statistic 2 [ℓ(θ̂) − ℓ(θ̂ with θ_j at the truth)]
    (`pinvi.learning.log_likelihood_ratio`; the other entries held at θ̂, which can only make the statistic larger
    than the profile likelihood's), its normaliser ratio from HMC draws of p(· | θ̂ with θ_j true) started at the
    learned chains. The likelihood-ratio analogue of z, valid where θ̂ sits at a boundary (a width run to zero).
    Returns (z_lr, their stderr)."""
    z, se = [], []
    for j in range(len(est)):
        theta_b = est.copy()
        theta_b[j] = true_flat[j]
        saved = params.values()
        params.set(params.unflat(theta_b))
        try:
            draws, _ = talos_draws(problem, res, q_hat, cfg, np.random.default_rng([cfg["seed"], 25, j]),
                                   [cfg["seed"], 26, j])
        finally:
            params.set(saved)
        r = log_likelihood_ratio(params, X, est, theta_b, draws)
        z.append(float(np.sign(est[j] - true_flat[j]) * np.sqrt(max(r["statistic"], 0.0))))
        se.append(r["stderr"])
    return np.array(z), np.array(se)


def data_deviation(params, truth, X, X_ref):
    """How unusual the demonstrations X are under the truth, with no learner: the one-step (Fisher scoring) move
    from the true θ, Δ = I⁻¹ (mean_X s − mean_ref s), s = ∂ log p̃/∂θ at the truth and I = Cov(s) over X_ref (draws
    of p at the truth, the held-out set: E_p[s] and I from them), z_data = Δ / √(diag(I⁻¹) (1/N + 1/M)) ≈ N(0, 1)
    for demonstrations drawn from p. To first order θ̂_MLE − θ ≈ Δ: z_data ≈ z where a miss is the data's, not the
    learner's. Returns (θ + Δ, z_data) in the order of `params.columns()`; the experts' values are restored."""
    saved = params.values()
    params.set(truth)
    try:
        F = [params.flat_rows(params.scores(A)[1]) for A in (X, X_ref)]
    finally:
        params.set(saved)
    info = np.atleast_2d(np.cov(F[1].T))
    delta = np.linalg.solve(info, F[0].mean(axis=0) - F[1].mean(axis=0))
    se = np.sqrt(np.diag(np.linalg.inv(info)) * (1.0 / len(X) + 1.0 / len(X_ref)))
    return params.flat(truth) + delta, delta / se


def data_check(cfg, out, verbose):
    """`--data-check`: `data_deviation` of the learn-talos demonstrations of each size (the cached ones), in
    data-check.md/.csv; seconds, no learner."""
    problem = learn_talos()
    data = talos_data(problem, cfg, out, verbose)
    n_train = max(cfg["talos_sizes"])
    params = Parameters(problem.target, problem.info["parameters"])
    cols = params.columns()
    rows = []
    for n in cfg["talos_sizes"]:
        one, z = data_deviation(params, problem.info["truth"], data["X"][:n], data["X"][n_train:])
        rows.append({"n": n, **{f"one-step {c}": v for c, v in zip(cols, one)},
                     **{f"z_data {c}": v for c, v in zip(cols, z)}, "max_abs_z_data": float(np.max(np.abs(z)))})
        log(f"learn-talos n={n}: the demonstrations' one-step θ {np.round(one, 4)}, z_data {np.round(z, 2)}")
    C.write_table(out, "data-check", rows, list(rows[0]), "learn-talos: how unusual the demonstrations are under "
                  "the truth (no learner)", notes=[data_deviation.__doc__.split("\n\n")[0].replace("\n    ", " ")])
    return rows


def envelope_deficit(log_w, log_envelope, f):
    """What rejection sampling under the envelope M misses, from draws of p: log_w = log p̃ − log q at the draws,
    f (N, k) a function of them. The sampler draws r ∝ q·min(p̃/q, M); with c = min(1, M q/p̃) it returns the share
    of p's mass it misses, E_p[1 − c], the bias of f's mean, E_r[f] − E_p[f] = E_p[f c]/E_p[c] − E_p[f], and the
    share of the draws above the envelope."""
    c = np.exp(np.minimum(0.0, log_envelope - np.asarray(log_w, float)))
    f = np.asarray(f, float)
    return 1.0 - float(np.mean(c)), (c @ f) / np.sum(c) - f.mean(axis=0), float(np.mean(c < 1))


def sampler_check(cfg, out, verbose):
    """`--sampler-check`: are learn-planar's exact demonstrations (`planar_demonstrations`, rejection sampling from
    a fitted mixture q) drawn from p? Per mode, a long HMC run within the mode (`hmc_draws`: 64 chains started at
    the mode's demonstrations, whitened by them; HMC does not leave the mode) measures two things. (1) The
    sampler's own error, with no demonstration involved: rejection under the final envelope M draws
    r ∝ q·min(p̃/q, M), so its deficit is the share of p's mass where p̃/q > M, m = E_p[(1 − M q/p̃)⁺] (total
    variation from p ≤ m/(1 − m)), and its bias on the end effector's mean offset from the goal is
    E_p[f c]/E_p[c] − E_p[f] with c = min(1, M q/p̃), both by the HMC draws. (2) The demonstrations' mean offset
    against HMC's, z per coordinate (SE: the demonstrations' and HMC's, by its ESS): the sampler's bias plus the
    data's chance deviation. In sampler-check.md/.csv."""
    problem = learn_planar()
    data = planar_data(problem, cfg, out, verbose)
    q = model_from_state(data, f"the demonstrations' cache in {out / 'data'}", "q/")
    X = np.asarray(data["X"], float)
    goals = problem.info["truth"]["goal.means"]
    E = end_effector(X)
    lab = np.asarray(data["labels"], int)                   # the mode each demonstration was drawn in
    sc = cfg["sampler_check"]
    rows = []
    for j in range(len(goals)):
        Xj = X[lab == j]
        rng = np.random.default_rng([cfg["seed"], 31, j])
        x0 = Xj[rng.choice(len(Xj), size=min(sc["chains"], len(Xj)), replace=False)]
        D, res = hmc_draws(problem.target, x0, sc["draws"], n_warmup=sc["warmup"], metric=Xj,
                           n_leapfrog=sc["n_leapfrog"], seed=[cfg["seed"], 32, j])
        D2 = D.reshape(-1, D.shape[-1])
        off = end_effector(D2).reshape(D.shape[0], D.shape[1], 2) - goals[j]
        m_h, se_h = off.reshape(-1, 2).mean(axis=0), off.reshape(-1, 2).std(axis=0) / np.sqrt(ess(off))
        log_w = np.asarray(problem.target.log_prob(D2)) - q.log_prob(D2)
        deficit, bias, above = envelope_deficit(log_w, data["log_envelope"][j], off.reshape(-1, 2))
        d = E[lab == j] - goals[j]
        m_d, se_d = d.mean(axis=0), d.std(axis=0, ddof=1) / np.sqrt(len(d))
        z = (m_d - m_h) / np.hypot(se_d, se_h)
        rows.append({"mode": j, "demonstrations": len(d), "demo offset x cm": 100 * m_d[0],
                     "demo offset y cm": 100 * m_d[1], "HMC offset x cm": 100 * m_h[0], "HMC offset y cm": 100 * m_h[1],
                     "z x": z[0], "z y": z[1], "p-mass above the envelope": deficit,
                     "p-share of HMC draws above": above, "sampler bias x cm": 100 * bias[0],
                     "sampler bias y cm": 100 * bias[1], "HMC accept": float(np.mean(res.accept_stat))})
        log(f"learn-planar mode {j}: demonstrations' offset {np.round(100 * m_d, 3)} cm, HMC {np.round(100 * m_h, 3)} "
            f"cm, z {np.round(z, 2)}; the sampler's deficit {deficit:.2e} of p's mass, its bias "
            f"{np.round(100 * bias, 4)} cm")
    C.write_table(out, "sampler-check", rows, list(rows[0]), "learn-planar: the exact demonstrations against HMC "
                  "within each mode", notes=[sampler_check.__doc__.split("\n\n")[0].replace("\n    ", " ")])
    return rows


def talos_study(cfg, methods, out, verbose):
    problem = learn_talos()
    target = problem.target
    truth = problem.info["truth"]
    data = talos_data(problem, cfg, out, verbose)
    X_all = data["X"]
    n_train = max(cfg["talos_sizes"])
    X_train, X_test = X_all[:n_train], X_all[n_train:]
    params = Parameters(target, problem.info["parameters"])
    params.set(truth)
    cols = params.columns()
    true_flat = params.flat(truth)
    q_true, _ = fit(problem, cfg["seed"], cfg["talos_q"], "learn-talos truth", verbose)
    ll_true = held_out_log_likelihood(target, X_test, q_true, n=cfg["n_is"], rng=np.random.default_rng([cfg["seed"], 21]))
    rows = [{"problem": "learn-talos", "method": "truth", "n": "", **dict(zip(cols, true_flat)),
             "heldout_ll": ll_true["mean"], "heldout_ll_se": ll_true["log_z_stderr"], "ess": ll_true["ess"]}]
    for n in cfg["talos_sizes"]:
        X = X_train[:n]
        theta0 = problem.info["initial"](problem, X)
        gm = direct_mixture(X, X_test, cfg["gmm_components"], cfg["gmm_reg"], cfg["seed"])
        z_data = data_deviation(params, truth, X, X_test)[1]
        rows.append({"problem": "learn-talos", "method": "direct mixture (EM)", "n": n, "heldout_ll": gm["heldout_ll"],
                     "heldout_ll_se": 0.0, "note": f"K = {gm['components']}, reg {gm['reg']:g}·var, train "
                                                   f"log-lik {gm['train_ll']:.2f} (best on the held-out set)"})
        log(f"learn-talos n={n}: direct mixture held-out log-lik {gm['heldout_ll']:.2f} (K {gm['components']}, "
            f"reg {gm['reg']:g})")
        for method in methods:
            tag = f"learn-talos_{method}_n{n}"
            res = run_method(method, problem, X, theta0, {**cfg, "q": cfg["talos_q"]}, cfg["talos_learn"],
                             cfg["seed"], verbose, out, tag)
            est = params.flat(res.values)
            q_hat, _ = fit(problem, cfg["seed"], cfg["talos_q"], f"{tag} θ̂", verbose)
            se, ess_se, se_is, hmc_rep = talos_standard_errors(problem, params, q_hat, res, n, cfg)
            ll = held_out_log_likelihood(target, X_test, q_hat, n=cfg["n_is"],
                                         rng=np.random.default_rng([cfg["seed"], 23]))
            z = np.abs(est - true_flat) / se
            z_free = free_z(params, est, true_flat, hmc_rep["se_free"])
            params.set(res.values)
            z_lr, z_lr_se = talos_likelihood_ratios(problem, params, est, true_flat, res, q_hat, X, cfg)
            z_is = np.abs(est - true_flat) / se_is
            row = {"problem": "learn-talos", "method": method if method == "pinvi" else
                   (f"cd-{cfg['cd']['k']}" if method == "cd" else "pcd"), "n": n, **dict(zip(cols, est)),
                   **{f"se {c}": s for c, s in zip(cols, se)}, **{f"z {c}": v for c, v in zip(cols, z)},
                   "max_z": float(np.max(z)), "within_2se": bool(np.all(z <= 2)),
                   **{f"z_lr {c}": v for c, v in zip(cols, z_lr)}, **{f"lr_se {c}": v for c, v in zip(cols, z_lr_se)},
                   "max_abs_z_lr": float(np.max(np.abs(z_lr))), "within_2se_lr": bool(np.all(np.abs(z_lr) <= 2)),
                   **{f"z_free {c}": v for c, v in zip(cols, z_free)}, "max_abs_z_free": float(np.max(np.abs(z_free))),
                   "within_2se_free": bool(np.all(np.abs(z_free) <= 2)),
                   **{f"z_data {c}": v for c, v in zip(cols, z_data)}, "max_abs_z_data": float(np.max(np.abs(z_data))),
                   "heldout_ll": ll["mean"], "heldout_ll_se": ll["log_z_stderr"], "ess": ll["ess"],
                   "se_ess": ess_se, "se_hmc_accept": hmc_rep["accept"], "se_seconds": hmc_rep["seconds"],
                   **{f"se_is {c}": v for c, v in zip(cols, se_is)}, "max_z_is_se": float(np.max(z_is)),
                   "q_accept": _nanmean(res.history["q_accept"]), "hmc_accept": _nanmean(res.history["accept"]),
                   "iterations": res.iterations, "evaluations": res.evaluations,
                   "seconds": res.seconds, "status": res.status}
            rows.append(row)
            log(f"{tag}: θ̂ {np.round(est, 4)} (truth {np.round(true_flat, 4)}), |θ̂ − θ|/SE {np.round(z, 2)} "
                f"(SE by IS: {np.round(z_is, 2)}), signed root of the likelihood ratio {np.round(z_lr, 2)}, "
                f"held-out log-lik {ll['mean']:.2f} ± {ll['log_z_stderr']:.2f} (truth {ll_true['mean']:.2f}, direct "
                f"mixture {gm['heldout_ll']:.2f})")
    params.set(truth)
    return rows, data, ll_true


# ------------------------------------------------------------------------------------------ coverage
def coverage_specs(cfg, key="coverage"):
    """The replications of a coverage study (cfg[key]: {size: count}): (n, r, rows of the held-out draws),
    disjoint, in order of size."""
    specs, start = [], 0
    for n, reps in sorted((int(k), int(v)) for k, v in cfg[key].items()):
        for r in range(reps):
            specs.append((n, r, slice(start, start + n)))
            start += n
    if start > cfg["held_out"]:
        raise ValueError(f"the coverage replications need {start} held-out draws; there are {cfg['held_out']}")
    return specs


def parse_replications(text, total):
    """"A:B" (either end optional) -> range of replication indices within [0, total); None: all."""
    if text is None:
        return range(total)
    try:
        a, b = (text.split(":") + [""])[:2] if ":" in text else (text, str(int(text) + 1))
        a, b = int(a or 0), int(b or total)
    except ValueError:
        raise SystemExit(f"learning.py: --replications takes A:B (integers), got {text!r}")
    if not 0 <= a < b <= total:
        raise SystemExit(f"learning.py: --replications {text!r} is outside 0:{total}")
    return range(a, b)


def coverage_replication(problem, params, true_flat, X, n, r, cfg, out, verbose):
    """One replication: learn θ from X (pinvi, the problem's settings), its SE by HMC draws at θ̂, signed z."""
    tag = f"coverage_n{n}_r{r}"
    res = run_method("pinvi", problem, X, problem.info["initial"](problem, X), {**cfg, "q": cfg["talos_q"]},
                     cfg["talos_learn"], cfg["seed"], verbose, out, tag)
    est = params.flat(res.values)
    q_hat, _ = fit(problem, cfg["seed"], cfg["talos_q"], f"{tag} θ̂", verbose)
    se, ess_se, _, hmc_rep = talos_standard_errors(problem, params, q_hat, res, n, cfg)
    cols = params.columns()
    H = np.array([res.history[c] for c in cols], float).T                    # (iterations, P)
    z = (est - true_flat) / se
    zf = free_z(params, est, true_flat, hmc_rep["se_free"])
    return {"n": n, "replication": r, **dict(zip(cols, est)), **{f"se {c}": v for c, v in zip(cols, se)},
            **{f"z {c}": v for c, v in zip(cols, z)}, "max_abs_z": float(np.max(np.abs(z))),
            "within_2se": bool(np.all(np.abs(z) <= 2)), **{f"z_free {c}": v for c, v in zip(cols, zf)},
            "max_abs_z_free": float(np.max(np.abs(zf))),
            **{f"mc {c}": v for c, v in zip(cols, np.std(H[-100:], axis=0) / se)},
            **{f"z_last {c}": v for c, v in zip(cols, (params.flat(res.last) - true_flat) / se)},
            "se_ess": ess_se, "se_hmc_accept": hmc_rep["accept"], "seconds": res.seconds, "status": res.status}


def coverage_summary(rows, cols):
    """Per size and over all: per parameter the share of |z| ≤ 2 and the mean z², and the share of replications
    with every parameter within two SE (and the same for z of the last iterate instead of the tail average)."""
    out = []
    for n, sel in by_size(rows):
        Z = np.array([[r[f"z {c}"] for c in cols] for r in sel])
        Zl = np.array([[r[f"z_last {c}"] for c in cols] for r in sel])
        Zf = np.array([[r[f"z_free {c}"] for c in cols] for r in sel])
        Zd = np.array([[r[f"z_data {c}"] for c in cols] for r in sel])
        out.append({"n": n, "replications": len(sel),
                    **{f"within {c}": float(np.mean(np.abs(Z[:, j]) <= 2)) for j, c in enumerate(cols)},
                    **{f"mean z² {c}": float(np.mean(Z[:, j] ** 2)) for j, c in enumerate(cols)},
                    "within (all entries)": float(np.mean(np.abs(Z) <= 2)), "mean z² (all entries)": float(np.mean(Z**2)),
                    "replications all within": float(np.mean(np.all(np.abs(Z) <= 2, axis=1))),
                    **{f"within (free) {c}": float(np.mean(np.abs(Zf[:, j]) <= 2)) for j, c in enumerate(cols)},
                    "z_free within (all entries)": float(np.mean(np.abs(Zf) <= 2)),
                    "z_free mean z² (all entries)": float(np.mean(Zf**2)),
                    "replications all within (free)": float(np.mean(np.all(np.abs(Zf) <= 2, axis=1))),
                    "z_data mean z² (all entries)": float(np.mean(Zd**2)),
                    "corr(z, z_data)": float(np.corrcoef(Z.ravel(), Zd.ravel())[0, 1]) if Z.size > 1 else float("nan"),
                    **{f"mean z_data² {c}": float(np.mean(Zd[:, j] ** 2)) for j, c in enumerate(cols)},
                    "z_last within (all entries)": float(np.mean(np.abs(Zl) <= 2)),
                    "z_last mean z² (all entries)": float(np.mean(Zl**2)),
                    "mc noise / SE (median)": float(np.median([[r[f"mc {c}"] for c in cols] for r in sel]))})
    return out


def replications(specs, which, folder, run_one):
    """Run the replications `which` of `specs` ((n, r, rows)): run_one(n, r, rows) -> dict, written to
    folder/rep-n<N>-<r>.json (skipped when there, so that processes in parallel can share the folder). Returns the
    rows of every replication, in order, once all are there, else None."""
    folder.mkdir(exist_ok=True)
    for i in which:
        n, r, rows = specs[i]
        path = folder / f"rep-n{n}-{r}.json"
        if path.is_file():
            log(f"{folder.name} n={n} replication {r}: from {path}")
            continue
        atomic_write_text(path, json.dumps(run_one(n, r, rows), indent=1, default=lambda o: np.asarray(o).tolist()))
    paths = [folder / f"rep-n{n}-{r}.json" for n, r, _ in specs]
    if not all(p.is_file() for p in paths):
        log(f"{folder.name}: {sum(p.is_file() for p in paths)} of {len(paths)} replications done; the table waits "
            "for all")
        return None
    out = []
    for p in paths:
        try:
            out.append(json.loads(p.read_text()))
        except ValueError as exc:
            raise SystemExit(f"learning.py: {p} is not a replication's JSON ({exc}); delete it to re-run it")
    return out


def coverage_study(cfg, which, out, verbose):
    """learn-talos: the replications `which` of `coverage_specs` (OUT/coverage/rep-n<N>-<r>.json, `replications`),
    then, if every replication is there, the table. Returns (rows, summary) or (None, None)."""
    problem = learn_talos()
    data = talos_data(problem, cfg, out, verbose)
    X_held = data["X"][max(cfg["talos_sizes"]):]
    params = Parameters(problem.target, problem.info["parameters"])
    true_flat = params.flat(problem.info["truth"])
    cols = params.columns()
    d = out / "coverage"
    specs = coverage_specs(cfg)

    def run_one(n, r, rows):
        row = coverage_replication(problem, params, true_flat, X_held[rows], n, r, cfg, d, verbose)
        log(f"coverage n={n} replication {r}: z {np.round([row[f'z {c}'] for c in cols], 2)}")
        return row
    done = replications(specs, which, d, run_one)
    if done is None:
        return None, None
    rows = []
    for row, (n, r, sl) in zip(done, specs):
        rest = np.ones(len(X_held), bool)
        rest[sl] = False                          # the data's own deviation against the other held-out draws
        z_data = data_deviation(params, problem.info["truth"], X_held[sl], X_held[rest])[1]
        rows.append({**row, **{f"z_data {c}": v for c, v in zip(cols, z_data)}})
    summary = coverage_summary(rows, cols)
    C.write_table(out, "coverage", rows, list(dict.fromkeys(k for r in rows for k in r)),
                  "learn-talos coverage: learned θ against the truth on disjoint demonstration sets",
                  notes=coverage_notes(cfg))
    coverage_figure(rows, cols, out / "coverage.png")
    return rows, summary


def planar_coverage_study(cfg, which, out, verbose):
    """learn-planar: the acceptance (every goal within GOAL_CM of the truth and every mode mass within MASS_ERR)
    replicated on disjoint sets of the held-out exact draws (cfg["planar_coverage"]; OUT/planar-coverage/,
    `replications`), with pinvi and the problem's settings as in the main study. Per replication the goal errors,
    z per goal coordinate (error / (s/√n_j)), the mode-mass errors, and the chance of "within GOAL_CM" for an
    efficient estimator with these SE, Π_j (1 − exp(−GOAL_CM²/(2 SE_j²))) (its error per coordinate normal with
    SE_j). Returns (rows, summary) or (None, None)."""
    problem = learn_planar()
    data = planar_data(problem, cfg, out, verbose)
    n_train = max(cfg["planar_sizes"])
    X_held, lab_held = data["X"][n_train:], np.asarray(data["labels"][n_train:], int)
    true_masses = np.asarray(data["masses"], float)
    d = out / "planar-coverage"
    specs = coverage_specs(cfg, "planar_coverage")

    def run_one(n, r, rows):
        tag = f"planar-coverage_n{n}_r{r}"
        X, counts = X_held[rows], np.bincount(lab_held[rows], minlength=3)
        res = run_method("pinvi", problem, X, problem.info["initial"](problem, X), {**cfg, "q": cfg["planar_q"]},
                         cfg["planar_learn"], cfg["seed"], verbose, d, tag)
        est = planar_estimate(problem, res, counts, true_masses, cfg, tag, verbose)[0]
        se = np.array([est[f"goal{j}_se_cm"] for j in range(3)])
        goals_ok = est["goal_err_max_cm"] <= GOAL_CM
        masses_ok = est["mass_err_max"] <= MASS_ERR
        return {"n": n, "replication": r, **est, "goals within": bool(goals_ok), "masses within": bool(masses_ok),
                "accepted": bool(goals_ok and masses_ok),
                "chance of goals within (efficient)": float(goals_chance(se)),
                "seconds": res.seconds, "status": res.status}
    rows = replications(specs, which, d, run_one)
    if rows is None:
        return None, None
    std_cm = 100 * float(problem.info["truth"]["goal.std"])
    ideal = {n: acceptance_chance(n, true_masses, std_cm) for n in {r["n"] for r in rows}}
    summary = []
    for n, sel in by_size(rows):
        Z = np.array([[r[f"z goal{j} {a}"] for j in range(3) for a in "xy"] for r in sel])
        summary.append({"n": n, "replications": len(sel),
                        "goals within": float(np.mean([r["goals within"] for r in sel])),
                        "chance (efficient)": float(np.mean([r["chance of goals within (efficient)"] for r in sel])),
                        "masses within": float(np.mean([r["masses within"] for r in sel])),
                        "accepted": float(np.mean([r["accepted"] for r in sel])),
                        **{f"goal{j} within": float(np.mean([r[f"goal{j}_err_cm"] <= GOAL_CM for r in sel]))
                           for j in range(3)},
                        "mean z² (goal coordinates)": float(np.mean(Z**2)),
                        "|z| ≤ 2 (goal coordinates)": float(np.mean(np.abs(Z) <= 2)),
                        "largest mass error": float(max(r["mass_err_max"] for r in sel)),
                        **{f"ideal learner: {k}": float(np.mean([ideal[r["n"]][k] for r in sel]))
                           for k in ("goals", "masses", "both")}})
    C.write_table(out, "planar-coverage", rows, list(dict.fromkeys(k for r in rows for k in r)),
                  "learn-planar coverage: the acceptance on disjoint sets of exact demonstrations",
                  notes=planar_coverage_notes(cfg))
    planar_coverage_figure(rows, problem.info["truth"]["goal.means"], out / "planar-coverage.png")
    return rows, summary


def goals_chance(se, goal_cm=GOAL_CM):
    """P(every goal within goal_cm) when each goal's error is normal with SE se[..., j] per coordinate (Rayleigh)."""
    return np.prod(1 - np.exp(-goal_cm**2 / (2 * np.asarray(se, float) ** 2)), axis=-1)


def acceptance_chance(n, masses, std_cm, goal_cm=GOAL_CM, mass_err=MASS_ERR):
    """The chance that an ideal learner meets learn-planar's acceptance from n exact demonstrations: the counts per
    mode multinomial(n, masses) (enumerated), its mode masses the data's mode fractions (the MLE of free weights
    for separated modes), each goal's error normal with SE std/√n_j per coordinate (no goal without a draw).
    Returns {"goals": P(every goal within goal_cm), "masses": P(every mass within mass_err), "both": P(both)}."""
    from scipy.stats import multinomial
    C = np.array([(a, b, n - a - b) for a in range(n + 1) for b in range(n + 1 - a)])
    pm = multinomial.pmf(C, n, np.asarray(masses, float) / np.sum(masses))
    goals = np.where(np.all(C > 0, axis=1), goals_chance(std_cm / np.sqrt(np.maximum(C, 1)), goal_cm), 0.0)
    within = np.all(np.abs(C / n - masses) <= mass_err, axis=1)
    return {"goals": float(pm @ goals), "masses": float(pm @ within), "both": float(pm @ (goals * within))}


def planar_coverage_figure(rows, goals, path):
    """Per goal, every replication's error vector (cm) against the GOAL_CM circle and the 2-SE circle."""
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(9, 3.2))
    t = np.linspace(0, 2 * np.pi, 200)
    for j, ax in enumerate(axes):
        E = np.array([[r[f"z goal{j} {a}"] * r[f"goal{j}_se_cm"] for a in "xy"] for r in rows])
        se = float(np.mean([r[f"goal{j}_se_cm"] for r in rows]))
        ax.plot(GOAL_CM * np.cos(t), GOAL_CM * np.sin(t), "k-", lw=1, label=f"{GOAL_CM:g} cm")
        ax.plot(2 * se * np.cos(t), 2 * se * np.sin(t), "k:", lw=1, label="2 SE (mean)")
        inside = np.linalg.norm(E, axis=1) <= GOAL_CM
        ax.scatter(E[:, 0], E[:, 1], s=16, c=np.where(inside, "C0", "C3"))
        lim = 1.15 * max(GOAL_CM, 2 * se, float(np.max(np.abs(E))))
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_aspect("equal")
        ax.set_title(f"goal {j} {np.round(goals[j], 2).tolist()}: {inside.sum()} of {len(E)} within", fontsize=8)
        ax.set_xlabel("error x (cm)", fontsize=8)
        ax.tick_params(labelsize=7)
        if j == 0:
            ax.set_ylabel("error y (cm)", fontsize=8)
            fig.legend(*ax.get_legend_handles_labels(), fontsize=7, loc="lower center", ncol=2)
    fig.suptitle(f"learn-planar: {len(rows)} disjoint sets of {rows[0]['n']} exact demonstrations; "
                 f"{np.mean([r['goals within'] for r in rows]):.0%} with every goal within {GOAL_CM:g} cm "
                 f"(an efficient estimator: {np.mean([r['chance of goals within (efficient)'] for r in rows]):.0%})",
                 fontsize=8)
    C.save_figure(fig, path)


def planar_coverage_notes(cfg):
    return [f"Replications: disjoint sets of the held-out exact draws (sizes × count {cfg['planar_coverage']}), each "
            "learned by pinvi from the problem's θ₀ with its settings (the main study's learner).",
            f"Acceptance per replication: every goal within {GOAL_CM:g} cm and every mode mass within {MASS_ERR:g} "
            "of the truth.",
            "z goal j x/y: the goal's error per coordinate in SE = s/√n_j (n_j: the replication's demonstrations "
            "of mode j): mean z² 1 and |z| ≤ 2 in 0.954 for an efficient estimator.",
            f"chance (efficient): Π_j (1 − exp(−{GOAL_CM:g}²/(2 SE_j²))), the probability that an estimator with "
            "normal errors of exactly these SE puts every goal within the distance (Rayleigh per goal).",
            "ideal learner: the chance of the acceptance for a learner as good as the data allow, before the data are "
            "drawn (`acceptance_chance`: counts per mode multinomial with the true masses, the masses learned as the "
            "data's mode fractions, each goal's error normal with SE s/√n_j); the share of replications accepted "
            "estimates the same chance for pinvi."]


def write_summary(path, title, command, tables, notes, t0):
    """A study's summary page: title, command, tables, notes and the time taken on this machine (atomic)."""
    text = [f"# {title}", "", f"Command: `{command}`", ""] + [x for t in tables for x in (t, "")]
    text += [f"- {n}" for n in notes] + ["", f"Total {time.perf_counter() - t0:.0f} s on {C.machine()}."]
    atomic_write_text(path, "\n".join(text) + "\n")
    log(f"{title}: done; {path}")


def by_size(rows):
    """(n, the rows of size n) for each size in order, then ("all", rows): the groups of a coverage summary."""
    return [(n, [r for r in rows if r["n"] == n]) for n in sorted({r["n"] for r in rows})] + [("all", rows)]


def coverage_main(args, cfg, out, command, t0):
    """`--coverage`: the coverage study of each problem in --problems (its `--replications`); the summaries in
    coverage-summary.md (learn-talos) and planar-coverage-summary.md. Returns the rows of the finished studies."""
    done = []
    if "learn-talos" in args.problems:
        specs = coverage_specs(cfg)
        rows, cov = coverage_study(cfg, parse_replications(args.replications, len(specs)), out, args.verbose)
        if rows is not None:
            cols = ["n", "replications", "within (all entries)", "mean z² (all entries)", "replications all within",
                    "z_free within (all entries)", "z_free mean z² (all entries)", "replications all within (free)",
                    "z_data mean z² (all entries)", "corr(z, z_data)", "z_last within (all entries)",
                    "z_last mean z² (all entries)", "mc noise / SE (median)"]
            per = ["n"] + [k for k in cov[0] if k.startswith(("within θ", "mean z² θ", "mean z_data² θ"))]
            write_summary(out / "coverage-summary.md", "learn-talos coverage", command,
                          [C.markdown_table(cov, cols), C.markdown_table(cov, per)], coverage_notes(cfg), t0)
            done += rows
    if "learn-planar" in args.problems:
        specs = coverage_specs(cfg, "planar_coverage")
        rows, cov = planar_coverage_study(cfg, parse_replications(args.replications, len(specs)), out, args.verbose)
        if rows is not None:
            write_summary(out / "planar-coverage-summary.md", "learn-planar coverage", command,
                          [C.markdown_table(cov, list(cov[0]))], planar_coverage_notes(cfg), t0)
            done += [{"problem": "learn-planar", **r} for r in rows]
    return done


def coverage_figure(rows, cols, path):
    """z of every replication per parameter (jittered by size), the ±2 band, and the share within it."""
    import matplotlib.pyplot as plt
    sizes = sorted({r["n"] for r in rows})
    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    ax.axhspan(-2, 2, color="0.92", zorder=0)
    for k, n in enumerate(sizes):
        Z = np.array([[r[f"z {c}"] for c in cols] for r in rows if r["n"] == n])
        off = (k - (len(sizes) - 1) / 2) * 0.25
        for j in range(len(cols)):
            ax.scatter(np.full(len(Z), j + off), Z[:, j], s=14, color=f"C{k}", label=f"n = {n}" if j == 0 else None)
    Z = np.array([[r[f"z {c}"] for c in cols] for r in rows])
    ax.set_xticks(range(len(cols)))
    ax.set_xticklabels([c.replace("θ:", "") for c in cols], fontsize=7)
    ax.set_ylabel("z = (θ̂ − θ) / SE", fontsize=8)
    ax.set_title(f"learn-talos: {len(rows)} disjoint demonstration sets; {np.mean(np.abs(Z) <= 2):.0%} of "
                 f"{Z.size} within 2 SE (calibrated: 95 %), mean z² {np.mean(Z**2):.2f}", fontsize=8)
    ax.legend(fontsize=7)
    C.save_figure(fig, path)


def coverage_notes(cfg):
    return [f"Replications: disjoint sets of the held-out HMC draws (sizes × count {cfg['coverage']}), each learned "
            "from the problem's θ₀ with its settings (the main study's learner), SE as in talos.md (HMC draws at θ̂).",
            "z = (θ̂ − θ)/SE signed; calibrated: |z| ≤ 2 with probability 0.954, E z² = 1; all 5 entries within "
            "2 in 0.954⁵ ≈ 0.79 of the replications if they were independent.",
            "z_free: z in the free coordinates (log of a width, SE(log σ̂) = SE(σ̂)/σ̂; the same z for the means).",
            "z_data: the replication's demonstrations' own deviation under the truth with no learner "
            "(`data_deviation` against the other held-out draws); corr(z, z_data) near 1: the learner follows its "
            "data, and mean z² follows the data's mean z_data².",
            "θ̂: the learner's tail average (the last quarter of the iterates, `pinvi.learning.tail_average`); mc: the "
            "standard deviation of θ over its last 100 iterations in SE (the Monte-Carlo noise that the average "
            "removes); z_last: z of the last iterate instead (SE at θ̂)."]


# ------------------------------------------------------------------------------------------ outputs
def planar_figure(figure, data, path):
    import matplotlib.pyplot as plt
    runs = figure["runs"]
    sizes = sorted({n for n, _ in runs})
    methods = list(dict.fromkeys(m for _, m in runs))
    goals, masses = figure["truth"]
    colours = {"pinvi": "C0", "pcd": "C3"}
    fig, axes = plt.subplots(2, len(sizes), figsize=(4.2 * len(sizes), 7.5), squeeze=False)
    E = end_effector(data["X"])
    for c, n in enumerate(sizes):
        ax = axes[0, c]
        ax.scatter(E[:n, 0], E[:n, 1], s=4, color="0.6", label=f"{n} demonstrations (end effector)")
        ax.scatter(goals[:, 0], goals[:, 1], s=900 * masses, facecolors="none", edgecolors="k", linewidths=1.5,
                   label="true goals (area ∝ mode mass)")
        for m in methods:
            if (n, m) in runs:
                g, mm = runs[(n, m)]
                ax.scatter(g[:, 0], g[:, 1], s=900 * np.asarray(mm), marker="x", color=colours.get(m, "C2"),
                           label=f"{m} (area ∝ mass)")
        ax.set_title(f"learn-planar, {n} demonstrations", fontsize=9)
        ax.set_aspect("equal")
        ax.legend(fontsize=6, loc="lower left")
        ax = axes[1, c]
        width = 0.8 / (len(methods) + 1)
        x = np.arange(3)
        ax.bar(x, masses, width, color="k", label="truth")
        for i, m in enumerate(methods):
            if (n, m) in runs:
                ax.bar(x + (i + 1) * width, runs[(n, m)][1], width, color=colours.get(m, "C2"), label=m)
        ax.set_xticks(x + 0.4 - width / 2)
        ax.set_xticklabels(["goal (7, 0)", "goal a = 1.0", "goal a = −0.8"], fontsize=7)
        ax.set_ylabel(f"mode mass (p within {MODE_RADIUS} of the goal)", fontsize=7)
        ax.legend(fontsize=7)
    C.save_figure(fig, path)


PLANAR_COLUMNS = ("method", "n", "goal0_err_cm", "goal1_err_cm", "goal2_err_cm", "goal0_se_cm", "goal1_se_cm",
                  "goal2_se_cm", "goal_err_max_cm", "w0", "w1", "w2", "weight_err_max", "std", "std_err", "mass0",
                  "mass1", "mass2", "mass_err_max", "count0", "count1", "count2", "heldout_ll", "heldout_ll_se", "ess",
                  "iterations", "evaluations", "seconds", "status")
PLANAR_SHOWN = ("method", "n", "goal0_err_cm", "goal1_err_cm", "goal2_err_cm", "goal_err_max_cm", "w0", "w1", "w2",
                "std", "mass0", "mass1", "mass2", "mass_err_max", "heldout_ll", "heldout_ll_se", "seconds")


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    args, cfg, out = parse_args(argv)
    out = C.out_dir(out)
    (out / "data").mkdir(exist_ok=True)
    t0 = time.perf_counter()
    results = {"command": C.command_line("learning.py", argv), "settings": {k: v for k, v in cfg.items()},
               "machine": C.machine()}
    summary = ["# Learning expert parameters from demonstrations", "", f"Command: `{results['command']}`", ""]
    rows_all = []
    if args.data_check:
        return data_check(cfg, out, args.verbose)
    if args.sampler_check:
        return sampler_check(cfg, out, args.verbose)
    if args.coverage:
        return coverage_main(args, cfg, out, results["command"], t0)
    if "learn-planar" in args.problems:
        rows, figure, data, ll_true = planar_study(cfg, args.methods, out, args.verbose)
        rows_all += rows
        C.write_table(out, "planar", rows, PLANAR_COLUMNS, "learn-planar: goals, weights and width from exact demonstrations",
                      notes=planar_notes(data, cfg))
        planar_figure(figure, data, out / "learning.png")
        summary += ["## learn-planar", "", C.markdown_table(rows, PLANAR_SHOWN), "", *[f"- {n}" for n in planar_notes(data, cfg)], ""]
        results["planar"] = rows
        results["planar_data"] = {k: np.asarray(v).tolist() for k, v in data.items() if k not in ("X", "labels", "settings")}
    if "learn-talos" in args.problems:
        rows, data, ll_true = talos_study(cfg, args.methods, out, args.verbose)
        rows_all += rows
        cols = ["method", "n"] + [k for k in rows[0] if k.startswith("θ:")]
        cols += ["max_z", "within_2se", "max_abs_z_free", "max_abs_z_data", "max_abs_z_lr", "within_2se_lr",
                 "max_z_is_se", "heldout_ll", "heldout_ll_se", "ess", "seconds", "note"]
        allcols = list(dict.fromkeys(k for r in rows for k in r))
        C.write_table(out, "talos", rows, allcols, "learn-talos: gripper target and balance margin from HMC demonstrations",
                      notes=talos_notes(data, cfg))
        summary += ["## learn-talos", "", C.markdown_table(rows, cols), "", *[f"- {n}" for n in talos_notes(data, cfg)], ""]
        results["talos"] = rows
        results["talos_data"] = {k: np.asarray(v).tolist() for k, v in data.items() if k not in ("X", "settings")}
    try:                                                    # a problem not run now keeps its last results
        previous = json.loads((out / "results.json").read_text()) if (out / "results.json").is_file() else {}
    except ValueError:
        previous = {}
    for name, key in (("planar", "learn-planar"), ("talos", "learn-talos")):
        if key not in args.problems and (out / f"{name}.md").is_file():
            summary += ["## " + key + " (from the last run)", "", *(out / f"{name}.md").read_text().splitlines()[2:], ""]
        if key not in args.problems:
            for k in (name, f"{name}_data"):
                if k in previous:
                    results[k] = previous[k]
                    results.setdefault("from_the_last_run", {})[k] = previous.get("command")
    summary += [f"Total {time.perf_counter() - t0:.0f} s on {results['machine']}."]
    (out / "summary.md").write_text("\n".join(summary) + "\n")
    (out / "results.json").write_text(json.dumps(results, indent=1, default=lambda o: np.asarray(o).tolist()))
    log(f"done in {time.perf_counter() - t0:.0f} s; tables in {out}")
    return rows_all


def planar_notes(data, cfg):
    m, se = np.asarray(data["masses"]), np.asarray(data["masses_stderr"])
    return [f"Demonstrations: exact draws of p at the true θ: mode masses {np.round(m, 4).tolist()} "
            f"(± {np.round(se, 4).tolist()}) from {cfg['pool']} importance draws of a mixture fitted to p̃ (ESS "
            f"{float(data['pool_ess']):.0f}; mass beyond 0.25 of every goal {float(data['outside']):.1e}), draws per "
            f"mode multinomial with these masses, within each mode rejection sampling from draws of the same mixture "
            f"with the envelope max p̃/q of the mode over all draws seen (acceptance "
            f"{np.round(np.asarray(data['acceptance']), 4).tolist()}, draws above the envelope "
            f"{np.asarray(data['violations']).tolist()} of {int(data['draws'])}, each raising the envelope and "
            f"thinning the draws accepted before; log envelope rise "
            f"{np.round(np.asarray(data['envelope_rise']), 2).tolist()}).",
            "Goal errors in cm after matching the learned goals to the true ones; goal SE = s/√n_j (n_j the "
            "demonstrations of mode j): the error of the goal's mean from n_j draws of width s.",
            "Mode masses: the share of p(· | θ̂) within 0.25 of each learned goal, by importance sampling with a "
            f"mixture fitted afresh to p̃(· | θ̂) ({cfg['n_is']} draws); mass_err_max against the true masses.",
            "Held-out log-likelihood: mean log p̃(x | θ̂) − log Ĉ(θ̂) over the held-out draws (SE: that of log Ĉ; "
            "the held-out set is the same for every row)."]


def talos_notes(data, cfg):
    learn, se = cfg["talos_learn"], cfg["talos_se"]
    return [f"Demonstrations: HMC at the true θ in whitened coordinates, {int(data['chains'])} chains × "
            f"{int(data['draws_per_chain'])} draws, R̂ {float(data['max_rhat']):.4f}, min ESS "
            f"{float(data['min_ess']):.0f}, thinned by {int(data['thin'])}, {int(data['evaluations'])} evaluations.",
            "pinvi: `learn(..., expectation=\"hmc\")`: persistent chains (" + f"{learn['chains']}" + ") started at "
            "draws of q, each iteration an independence move proposed by q and " + f"{learn['hmc_steps']}" + " HMC "
            "transitions in q-whitened coordinates, E_p[score] the average over the chains' states (IS with q, the "
            "earlier estimator, carried q's under-coverage of p into θ̂: gripper std 0.0176 at n = 200, z 7.1).",
            "SE: the asymptotic standard error of the MLE at θ̂, √diag(I⁻¹/n), I = Cov_p[∂ log p̃/∂θ] from HMC draws "
            f"of p(· | θ̂) (`hmc_draws`: the {learn['chains']} learned chains continued, {se['warmup']} warm-up "
            f"and {se['draws']} draws each, whitened by {se['metric']} draws of a mixture fitted to p̃(· | θ̂); its "
            "ESS se_ess); z = |θ̂ − θ|/SE; z_free the same in the free coordinates (log of a width: "
            "SE(log σ̂) = SE(σ̂)/σ̂, closer to N(0, 1) at small n). θ̂: the learner's tail average (the last quarter "
            "of its iterates). For comparison se_is/max_z_is_se: I by importance sampling with that "
            "mixture (biased where it under-covers p).",
            "z_lr: the signed root of the likelihood-ratio statistic 2 [ℓ(θ̂) − ℓ(θ̂ with that entry at the truth)] "
            "(`log_likelihood_ratio`: the normalisers' ratio by importance sampling from HMC draws of p(· | θ̂ with "
            "that entry true), the other entries held at θ̂), its stderr lr_se on the statistic; ≈ z where the "
            "log-likelihood is quadratic, and still valid where θ̂ sits at a boundary (a width run towards zero "
            "when no demonstration reaches the inequality's soft edge, e.g. the balance width at n = 50, seed 0: "
            "there the asymptotic SE is not a measure of the uncertainty). |z_lr| ≤ 2: the truth inside the likelihood "
            "interval of two standard errors (a likelihood drop of 2).",
            "z_data: the demonstrations' own deviation under the truth, no learner (the one-step move from the "
            "true θ by the data's scores, E_p and I from the held-out draws; `data_deviation`): z ≈ z_data where a "
            "miss is the data's.",
            "Direct mixture: Gaussian mixtures fitted by EM to the same demonstrations on the 34-D chart, the best of "
            "K × regularisation on the held-out set itself."]


if __name__ == "__main__":
    main()
