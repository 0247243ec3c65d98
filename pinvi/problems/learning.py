"""The learning problems of the shared benchmark definitions ("learning"): expert parameters from demonstrations.

* **learn-planar** — planar4's 10-link arm and prior N(0, diag(1.0², 0.2², …)); the goal expert is the mixture
  Σ_j w_j N(e(x) | g_j, s² I) with g_j = 7 (cos a_j, sin a_j), a = (0, 1.0, −0.8) rad, w = (0.5, 0.3, 0.2),
  s = 0.05. Unknown: g, w, s ("goal.means", "goal.weights", "goal.std"). Demonstrations are exact draws
  (`planar_demonstrations`): the mode masses (the share of p's mass within 0.25 of each g_j) from ≥ 10⁶
  importance draws of a mixture fitted to p̃, the number of draws per mode multinomial with these masses, and
  within each mode rejection sampling from draws of the same mixture with the envelope max p̃/q of the mode
  over all the draws seen (raised, with the accepted draws thinned to match, when a fresh draw exceeds it). The
  ratio p̃/q is unbounded, so the draws miss the share of p's mass where it exceeds the final envelope: measured
  with HMC draws of p by `scripts/learning.py --sampler-check`, 2·10⁻⁴ to 1.6·10⁻³ per mode (seeds 0–2).
* **learn-talos** — talos34 with the left-gripper mean (0.1, 0.5, 1.0), gripper σ = 0.02 and balance σ = 0.01
  unknown ("gripper.mean", "gripper.std", "balance.std"); demonstrations from a long HMC run at the true values
  (`talos_demonstrations`: R̂ ≤ 1.01 checked, the chains thinned to about one draw per effective sample).

Each builder returns a `Problem` whose recipe fits q to p̃(· | θ) at the experts' current θ, with
`info["truth"]` (the true θ), `info["parameters"]` ({name: constraint}), `info["initial"]` (a function
(problem, X) → θ₀ from the demonstrations: where learning starts) and `info["learning"]`, the tested settings of
`pinvi.learning.learn` for it (iterations, step sizes, the estimator of E_p and its options; `learn(target, X,
parameters, q, **info["learning"])` minus "refresh_every" for learn-planar, which needs a refresh function).
"""

import copy
import itertools

import numpy as np
from scipy.special import logsumexp

from pinvi.evaluation.hmc import HMC, ess, split_rhat
from pinvi.experts import Gaussian
from pinvi.experts.mixture import GaussianMixtureExpert
from pinvi.inference.recipes import ClimbedStart, Recipe
from pinvi.inference.recipes import SeededStart
from pinvi.inference.rules import IBLR, WhitenedAdam
from pinvi.inference.starts import weighted_em
from pinvi.learning import whitening
from pinvi.problems.base import Problem, radius
from pinvi.problems.benchmarks import PLANAR4_PRIOR_STD, TALOS_GRIPPER, TALOS_START, end_effector, talos34_terms, talos_box
from pinvi.robot import load_robot
from pinvi.target import Target, Term
from pinvi.transformations.frames import FramePosition
from pinvi.transformations.joints import JointCoordinates

__all__ = ["LEARNING", "LEARN_PLANAR_SETTINGS", "LEARN_TALOS_SETTINGS", "learn_planar", "learn_talos", "PLANAR_ANGLES", "PLANAR_GOALS", "PLANAR_WEIGHTS", "PLANAR_STD",
           "MODE_RADIUS", "TALOS_GRIPPER_STD", "TALOS_BALANCE_STD", "goal_masses", "match_goals",
           "planar_demonstrations", "talos_demonstrations", "planar_initial", "talos_initial"]

PLANAR_ANGLES = np.array([0.0, 1.0, -0.8])
PLANAR_GOALS = 7.0 * np.stack([np.cos(PLANAR_ANGLES), np.sin(PLANAR_ANGLES)], axis=1)
PLANAR_WEIGHTS = np.array([0.5, 0.3, 0.2])
PLANAR_STD = 0.05
MODE_RADIUS = 0.25                     # a mode's mass: the share of p's mass within 0.25 of its goal
PLANAR_INITIAL_STD = 0.15              # where learning starts: 3 × the true width
TALOS_GRIPPER_STD = 0.02
TALOS_BALANCE_STD = 0.01
TALOS_INITIAL_STD = 0.05               # where learning starts: both widths 0.05


# ------------------------------------------------------------------------------------------ learn-planar
def learn_planar_recipe():
    """The q of learn-planar at any θ: 1024 climbed quasi-random starts of the prior, the K = 64 best (a quota per
    cluster), natural-gradient (iBLR) steps, weights by mirror descent after 20 % of the budget, splits at 30 % and
    60 % (64 → 256 components), 300 k evaluations (at the true θ: −ELBO 11.83, importance ESS 26 % of the draws,
    log C −11.68)."""
    return Recipe(components=64, start=ClimbedStart(starts=1024, climb_steps=150, std=PLANAR4_PRIOR_STD),
                  rule=IBLR(samples=4.0, beta=0.15, beta_weights=0.1, allocation=0.5), evaluations=300_000,
                  decay=0.01 / 0.15, weight_freeze=0.2, splits=(0.3, 0.6),
                  note="learn-planar q at the true θ: −ELBO 11.83, ESS 26 %")


def planar_initial(problem, X):
    """θ₀ from the demonstrations: goals at the centres of a 3-component EM fit to their end-effector positions,
    uniform weights, width 0.15."""
    e = end_effector(X)
    J = len(PLANAR_WEIGHTS)
    if len(e) < J:
        raise ValueError(f"learn-planar needs at least {J} demonstrations to place {J} goals, got {len(e)}")
    _, mu, _ = weighted_em(e, np.ones(len(e)), J, seed=0, reg=1e-6)
    order = np.argsort(np.arctan2(mu[:, 1], mu[:, 0]))[::-1]        # by angle, as the true goals: 1.0, 0, −0.8
    mu = mu[order][[1, 0, 2]]
    return {"goal.means": mu, "goal.weights": np.full(J, 1.0 / J), "goal.std": np.array(PLANAR_INITIAL_STD)}


# the tested settings of `pinvi.learning.learn` per problem (info["learning"])
LEARN_PLANAR_SETTINGS = dict(iterations=200, lr={"goal.means": 0.01, "goal.weights": 0.02, "goal.std": 0.02},
                             samples=2000, q_steps=2, refit_steps=30, refit_ess=0.05, refresh_every=60)
# in 34-D q's importance weights degenerate (ESS ≈ 20 of 10⁵): E_p from q-started persistent HMC chains
LEARN_TALOS_SETTINGS = dict(iterations=400, lr={"gripper.mean": 0.005, "gripper.std": 0.03, "balance.std": 0.03},
                            q_steps=3, expectation="hmc", chains=256, hmc_steps=2, n_leapfrog=16, burn_in=50,
                            rewhiten_every=25)


def learn_planar():
    r = load_robot("planar10")
    goal = GaussianMixtureExpert(PLANAR_GOALS, PLANAR_WEIGHTS, PLANAR_STD)
    terms = [Term(JointCoordinates(), Gaussian(np.zeros(10), std=PLANAR4_PRIOR_STD), name="prior"),
             Term(FramePosition("ee", rows=[0, 1]), goal, name="goal")]
    target = Target(r, terms, name="learn-planar")

    def goal_ok(u):
        g = target.terms[1].expert
        d = np.min(np.linalg.norm(u[:, None] - g.means[None], axis=2), axis=1)
        return d <= radius(2) * float(g.std)
    truth = {"goal.means": PLANAR_GOALS.copy(), "goal.weights": PLANAR_WEIGHTS.copy(), "goal.std": np.array(PLANAR_STD)}
    return Problem("learn-planar", r, target, -np.pi * np.ones(10), np.pi * np.ones(10), {"goal": goal_ok},
                   "planar4's arm and prior, three goals with unknown positions, masses and width (learning)",
                   {"truth": truth, "parameters": {"goal.means": "real", "goal.weights": "simplex", "goal.std": "positive"},
                    "initial": planar_initial, "mode_radius": MODE_RADIUS, "end_effector": end_effector,
                    "learning": copy.deepcopy(LEARN_PLANAR_SETTINGS)},
                   recipe=learn_planar_recipe())


def match_goals(estimated, truth):
    """The permutation of the estimated goals (J, d) that minimises the summed distance to the true ones: an index
    array `perm` with estimated[perm[j]] matched to truth[j]."""
    estimated, truth = np.asarray(estimated, float), np.asarray(truth, float)
    J = len(truth)
    best = min(itertools.permutations(range(J)),
               key=lambda p: np.sum(np.linalg.norm(estimated[list(p)] - truth, axis=1)))
    return np.array(best)


def goal_masses(target, q, goals, n=100_000, rng=None, mode_radius=MODE_RADIUS, chunk=20_000):
    """The share of p's mass within `mode_radius` of each goal (end-effector distance), by self-normalised
    importance sampling with q from n draws. Returns dict masses (J,), stderr (J,) (the delta-method standard
    error of a ratio estimate), outside (the share beyond every goal's radius), ess, log_z."""
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    goals = np.asarray(goals, float)
    lw, inside = [], []
    for s in range(0, n, chunk):
        X = q.sample(min(chunk, n - s), rng)
        lw.append(np.asarray(target.log_prob(X), float) - q.log_prob(X))
        inside.append(np.linalg.norm(end_effector(X)[:, None] - goals[None], axis=2) <= mode_radius)
    lw, inside = np.concatenate(lw), np.concatenate(inside).astype(float)
    w = np.exp(lw - logsumexp(lw))
    m = w @ inside
    se = np.sqrt(np.sum(w[:, None] ** 2 * (inside - m) ** 2, axis=0))
    return {"masses": m, "stderr": se, "outside": float(1.0 - np.sum(w * (inside.sum(axis=1) > 0))),
            "ess": float(1.0 / np.sum(w**2)), "log_z": float(logsumexp(lw) - np.log(n))}


def planar_demonstrations(problem, n, q, seed=0, pool=1_000_000, safety=1.0, chunk=50_000, max_draws=50_000_000):
    """n exact draws of learn-planar's p at the experts' current θ (see the module docstring), in random order.

    q: a mixture fitted to p̃ (`pinvi.solve(problem)`); pool: the importance draws of the mode masses and the
    envelopes; safety: the factor of the first envelope (M_j = safety · max p̃/q of mode j over the pool). When a
    fresh draw of mode j has p̃/q above M_j, M_j rises to it and the draws accepted so far are kept with probability
    min(1, w/M_new) / min(1, w/M_old), so that every draw seen is a rejection sample under the final envelope,
    which is at least the largest p̃/q of the mode among all the draws (pool and fresh). Returns (X (n, 10), labels
    (n,) the mode of each draw, report dict: masses, masses_stderr, counts, acceptance per mode, violations (fresh
    draws above the envelope of their time), envelope_rise (log M_final − log M_pool), log_envelope (log M_final:
    the draws of p where log p̃ − log q exceeds it are the ones the sampler under-represents), draws used, pool
    ESS)."""
    rng = np.random.default_rng([int(seed), 101])
    target = problem.target
    goals = target.terms[1].expert.means
    J = len(goals)

    def draw(m):
        X = q.sample(m, rng)
        lw = np.asarray(target.log_prob(X), float) - q.log_prob(X)
        d = np.linalg.norm(end_effector(X)[:, None] - goals[None], axis=2)
        lab = np.where(np.min(d, axis=1) <= MODE_RADIUS, np.argmin(d, axis=1), -1)
        return X, lw, lab

    lws, labs = [], []
    for s in range(0, pool, chunk):
        _, lw, lab = draw(min(chunk, pool - s))
        lws.append(lw)
        labs.append(lab)
    lw, lab = np.concatenate(lws), np.concatenate(labs)
    w = np.exp(lw - logsumexp(lw))
    onehot = (lab[:, None] == np.arange(J)[None]).astype(float)
    masses = w @ onehot
    stderr = np.sqrt(np.sum(w[:, None] ** 2 * (onehot - masses) ** 2, axis=0))
    if np.any([not np.any(lab == j) for j in range(J)]):
        raise RuntimeError("the importance pool has no draw in some mode: q misses it")
    envelope = np.array([np.max(lw[lab == j]) for j in range(J)]) + np.log(safety)
    envelope0 = envelope.copy()
    counts = rng.multinomial(n, masses / masses.sum())
    kept_x = [np.zeros((0, int(target.dim))) for _ in range(J)]
    kept_lw = [np.zeros(0) for _ in range(J)]
    drawn, violations, tried = 0, np.zeros(J, int), np.zeros(J, int)
    while any(len(kept_lw[j]) < counts[j] for j in range(J)):
        if drawn >= max_draws:
            raise RuntimeError(f"rejection sampling did not finish within {max_draws} draws of q")
        Xf, lwf, labf = draw(chunk)
        drawn += chunk
        for j in range(J):
            sel = labf == j
            tried[j] += int(sel.sum())
            top = np.max(lwf[sel]) if np.any(sel) else -np.inf
            if top > envelope[j]:
                # a draw above the envelope: raise it, and thin the draws accepted so far by a_new / a_old so that
                # every draw seen is a rejection sample under the new envelope (exact)
                violations[j] += int(np.sum(lwf[sel] > envelope[j]))
                keep_old = np.log(rng.random(len(kept_lw[j]))) < (np.minimum(kept_lw[j] - top, 0.0)
                                                                  - np.minimum(kept_lw[j] - envelope[j], 0.0))
                kept_x[j], kept_lw[j] = kept_x[j][keep_old], kept_lw[j][keep_old]
                envelope[j] = top
            keep = sel & (np.log(rng.random(chunk)) < lwf - envelope[j])
            kept_x[j] = np.concatenate([kept_x[j], Xf[keep]])
            kept_lw[j] = np.concatenate([kept_lw[j], lwf[keep]])
    parts = [kept_x[j][:counts[j]] for j in range(J)]
    X = np.concatenate(parts)
    labels = np.repeat(np.arange(J), counts)
    order = rng.permutation(n)
    accepted = np.array([len(kept_lw[j]) for j in range(J)])
    report = {"masses": masses, "masses_stderr": stderr, "counts": counts, "pool": pool,
              "pool_ess": float(1.0 / np.sum(w**2)), "outside": float(np.sum(w[lab < 0])),
              "acceptance": accepted / np.maximum(tried, 1), "violations": violations, "draws": drawn,
              "envelope_rise": envelope - envelope0, "log_envelope": envelope}
    return X[order], labels[order], report


# ------------------------------------------------------------------------------------------ learn-talos
def talos_initial(problem, X):
    """θ₀ from the demonstrations: the gripper mean at their mean gripper position, both widths 0.05."""
    u = problem.target.evaluate_terms(X, grad=False)["gripper"][0]
    return {"gripper.mean": u.mean(axis=0), "gripper.std": np.array(TALOS_INITIAL_STD),
            "balance.std": np.array(TALOS_INITIAL_STD)}


def learn_talos_recipe():
    """The q of learn-talos at any θ (fixed here, not talos34's current recipe, so that the study does not move with
    it): projected seeding (the Talos start box and pull), whitened Adam relative to the starting factors (S = 10;
    means 0.01, factors 0.05, weights fixed), K = 50, 600 steps (at the true θ: −ELBO −24.6)."""
    refine = WhitenedAdam(samples=10, rewhiten_every=0, lr={"means": 0.01, "chol_raw": 0.05, "logits": 0.0})
    return Recipe(components=50, start=SeededStart(**TALOS_START), rule=refine, steps=600, weight_freeze=1.0,
                  note="learn-talos q: −ELBO −24.6 at the true θ")


def learn_talos():
    r = load_robot("talos")
    terms, checks = talos34_terms(r, gripper=TALOS_GRIPPER, gripper_std=TALOS_GRIPPER_STD)
    lo, hi = talos_box(r)
    truth = {"gripper.mean": TALOS_GRIPPER.copy(), "gripper.std": np.array(TALOS_GRIPPER_STD),
             "balance.std": np.array(TALOS_BALANCE_STD)}
    return Problem("learn-talos", r, Target(r, terms, name="learn-talos"), lo, hi, checks,
                   "talos34 with the left-gripper mean and width and the balance margin unknown (learning)",
                   {"truth": truth, "parameters": {"gripper.mean": "real", "gripper.std": "positive",
                                                   "balance.std": "positive"},
                    "initial": talos_initial, "right_arm": [r.tangent_index(f"arm_right_{i}_joint") for i in range(1, 8)],
                    "learning": copy.deepcopy(LEARN_TALOS_SETTINGS)},
                   recipe=learn_talos_recipe())


def talos_demonstrations(problem, n, q, seed=0, chains=32, n_leapfrog=16, warmup=500, draws=4000, pilot=1000,
                         max_rhat=1.01, extend=3, thin=None):
    """n draws of learn-talos's p at the experts' current θ from a long HMC run (`pinvi.evaluation.hmc`).

    The feet make the base pose and the legs strongly correlated, which a diagonal mass matrix cannot follow
    (plain HMC, 8 chains × 1500 draws: R̂ 1.48, min ESS 15); so HMC runs in whitened coordinates x = m + L z
    (a dense metric): L from the covariance of 10 000 draws of q (a mixture fitted to p̃), then again from the
    pilot run's draws. Stage 1 (pilot): `chains` chains started at draws of q, `warmup` adaptation iterations,
    `pilot` draws each. Stage 2: re-whitened by the pilot's covariance, started at the pilot's last states,
    `warmup` more adaptation iterations and `draws` draws per chain; while the worst split-R̂ exceeds max_rhat the
    run continues (at most `extend` times, the same number of draws again). The draws are thinned to one in
    ⌈C·N / min ESS⌉ (or `thin` if given) and n of them taken at random (ValueError if fewer remain). Returns (X (n, 34), report
    dict: max_rhat, min_ess, thin, kept, evaluations, seconds, acceptance, step_size, rhat_ok)."""
    rng = np.random.default_rng([int(seed), 202])
    target = problem.target
    W = whitening(target, q.sample(10_000, rng))
    x0 = q.sample(chains, rng)
    res = HMC(W, n_chains=chains, n_leapfrog=n_leapfrog, step_size=0.1, seed=[int(seed), 203]).run(
        W.to_z(x0), n_draws=pilot, n_warmup=warmup)
    evaluations, seconds = res.evaluations, res.seconds
    pilot_x = W.to_x(res.samples.reshape(-1, target.dim))
    last = W.to_x(res.samples[:, -1])
    W = whitening(target, pilot_x)
    res = HMC(W, n_chains=chains, n_leapfrog=n_leapfrog, step_size=float(np.mean(res.step_size)),
              seed=[int(seed), 204]).run(W.to_z(last), n_draws=draws, n_warmup=warmup)
    evaluations += res.evaluations
    seconds += res.seconds
    Z = res.samples
    for i in range(extend):
        if np.max(split_rhat(W.to_x(Z.reshape(-1, target.dim)).reshape(Z.shape))) <= max_rhat:
            break
        more = HMC(W, n_chains=chains, n_leapfrog=n_leapfrog, step_size=res.step_size, adapt_mass=False,
                   inv_mass=res.inv_mass, seed=[int(seed), 205 + i]).run(Z[:, -1], n_draws=draws, n_warmup=0)
        Z = np.concatenate([Z, more.samples], axis=1)
        evaluations += more.evaluations
        seconds += more.seconds
    samples = W.to_x(Z.reshape(-1, target.dim)).reshape(Z.shape)
    rhat, e = np.max(split_rhat(samples)), np.min(ess(samples))
    thin = int(np.ceil(samples.shape[0] * samples.shape[1] / e)) if thin is None else int(thin)
    kept = samples[:, ::thin].reshape(-1, samples.shape[2])
    if len(kept) < n:
        raise ValueError(f"the HMC run gave {len(kept)} draws after thinning by {thin} (min ESS {e:.0f}); "
                         f"{n} are needed: give more draws")
    X = kept[rng.choice(len(kept), size=n, replace=False)]
    report = {"max_rhat": float(rhat), "min_ess": float(e), "thin": thin, "kept": int(len(kept)),
              "draws_per_chain": int(samples.shape[1]), "chains": chains, "evaluations": int(evaluations),
              "seconds": float(seconds), "acceptance": float(np.mean(res.acceptance_rate)),
              "step_size": float(np.mean(res.step_size)), "rhat_ok": bool(rhat <= max_rhat)}
    return X, report


LEARNING = {"learn-planar": learn_planar, "learn-talos": learn_talos}
