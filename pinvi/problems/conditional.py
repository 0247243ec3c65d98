"""Conditional benchmark problems (benchmarks.md, "conditional"): a target p̃(x | y) with a task parameter y,
the task distribution p(y), and per-sample success checks.

- panda7c: panda7 with the gripper target y ~ U([0.3, 0.7] × [−0.3, 0.3] × [0.2, 0.6]) and σ = 0.01;
- talos34c: talos34 with the left-gripper target y ~ U([0.0, 0.4] × [0.3, 0.7] × [0.7, 1.2]);
- talos34f: talos34 with the left sole target moved by y = (dx, dy, dyaw) ~ U([−0.15, 0.15] × [0, 0.15] ×
  [−0.3, 0.3]): position LEFT_SOLE + (dx, dy, 0), rotation target Rz(dyaw), and the support polygon the convex
  hull of the two target sole rectangles.

Support polygon of talos34f. A sole rectangle is the sole frame's origin ± SOLE_HALF = (0.10, 0.05) in the
sole's axes (the talos34 SUPPORT rectangle is exactly the hull of the two at y = 0). The hull of the eight
corners has between 4 and 8 edges depending on y, and `pinvi.experts.ConvexPolygon` rejects repeated or
collinear vertices (the y = 0 hull has collinear corners). So the balance expert here is `HalfPlanes`, the
same soft polygon written on its edge lines, Σ_e log Φ((b_e − n_eᵀ u)/σ), with per-sample lines from
`support_lines`: every supporting line of the eight corners (all corners on its inner side), duplicates
(collinear corners) merged, padded to a fixed 8 lines with inert half-planes (offset 10³ m: log Φ = 0 and
zero gradient in float64). At y = 0 it equals talos34's ConvexPolygon(SUPPORT, 0.01) exactly.
"""

from dataclasses import dataclass, field

import numpy as np

import time

from pinvi.experts import Gaussian, HalfPlanes
from pinvi.inference.objectives import neg_elbo
from pinvi.inference.recipes import ConditionalSeededStart, Recipe, SeededStart
from pinvi.inference.rules import WhitenedAdam
from pinvi.problems.base import CDF_MARGIN, Problem, radius, soft_box_term, unmet_objectives
from pinvi.problems.benchmarks import (LEFT_SOLE, RIGHT_SOLE, SUPPORT, TALOS_GRIPPER, TALOS_START, talos34_terms,
                                       talos_box)
from pinvi.robot import load_robot
from pinvi.target import Target, Term
from pinvi.tasks import BoxSampler, FixedTask
from pinvi.transformations.frames import FramePosition

SOLE_HALF = np.array([0.10, 0.05])
N_LINES = 8
PAD_OFFSET = 1e3

PANDA7C_BOX = (np.array([0.3, -0.3, 0.2]), np.array([0.7, 0.3, 0.6]))
TALOS34C_BOX = (np.array([0.0, 0.3, 0.7]), np.array([0.4, 0.7, 1.2]))
TALOS34F_BOX = (np.array([-0.15, 0.0, -0.3]), np.array([0.15, 0.15, 0.3]))


def rot_z(yaw):
    """Rz(yaw) (N, 3, 3) for yaw (N,)."""
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros(np.shape(yaw) + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def sole_corners(center, yaw):
    """Corners (N, 4, 2) of sole rectangles centred at center (N, 2), turned by yaw (N,), counter-clockwise."""
    signs = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) * SOLE_HALF
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = c * signs[None, :, 0] - s * signs[None, :, 1]
    y = s * signs[None, :, 0] + c * signs[None, :, 1]
    return np.asarray(center)[:, None, :] + np.stack([x, y], axis=-1)


def foot_targets(Y):
    """The left sole's target position (N, 3) and rotation (N, 3, 3) for talos34f task parameters Y (N, 3)."""
    Y = np.asarray(Y, float)
    pos = LEFT_SOLE + np.c_[Y[:, 0], Y[:, 1], np.zeros(len(Y))]
    return pos, rot_z(Y[:, 2])


def _lines_of_points(P, tol=1e-9):
    """Supporting lines of point sets P (N, V, 2): normals (N, N_LINES, 2), offsets (N, N_LINES), count (N,)."""
    N, V, _ = P.shape
    i, j = np.array([(a, b) for a in range(V) for b in range(V) if a != b]).T
    t = P[:, j] - P[:, i]                                               # (N, C, 2)
    length = np.linalg.norm(t, axis=-1)
    ok = length > tol
    n = np.stack([t[..., 1], -t[..., 0]], axis=-1) / np.where(ok, length, 1.0)[..., None]
    b = np.sum(n * P[:, i], axis=-1)
    side = np.einsum("ncd,nvd->ncv", n, P) - b[..., None]               # ≤ 0: inside
    valid = ok & np.all(side <= tol, axis=-1)
    if np.any(valid.sum(1) > 2 * N_LINES):
        raise ValueError(f"support hull: more than {2 * N_LINES} supporting segments (too many collinear corners)")
    first = np.argsort(~valid, axis=1, kind="stable")[:, :2 * N_LINES]    # the valid candidates first
    n, b = np.take_along_axis(n, first[..., None], axis=1), np.take_along_axis(b, first, axis=1)
    valid = np.take_along_axis(valid, first, axis=1)
    same = (np.linalg.norm(n[:, :, None] - n[:, None, :], axis=-1) < 1e-7) & \
           (np.abs(b[:, :, None] - b[:, None, :]) < 1e-9)
    earlier = np.tril(np.ones((n.shape[1], n.shape[1]), bool), -1)     # c' < c
    dup = np.any(same & earlier[None] & valid[:, None, :], axis=-1)
    keep = valid & ~dup
    count = keep.sum(1)
    if np.any(count > N_LINES) or np.any(count < 3):
        raise ValueError(f"support hull with {count.min()}..{count.max()} edges (expected 3..{N_LINES})")
    order = np.argsort(~keep, axis=1, kind="stable")[:, :N_LINES]
    normals = np.take_along_axis(n, order[..., None], axis=1)
    offsets = np.take_along_axis(b, order, axis=1)
    pad = np.arange(N_LINES)[None] >= count[:, None]
    normals[pad] = [1.0, 0.0]
    offsets[pad] = PAD_OFFSET
    return normals, offsets, count


def support_lines(Y):
    """Edge lines of the support polygon (hull of both target sole rectangles) for talos34f task parameters
    Y (N, 3): unit outward normals (N, 8, 2), offsets (N, 8) (inside: nᵀu ≤ b), number of real edges (N,)."""
    Y = np.asarray(Y, float)
    uniq, inv = np.unique(Y, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    pos, _ = foot_targets(uniq)
    left = sole_corners(pos[:, :2], uniq[:, 2])
    right = sole_corners(np.broadcast_to(RIGHT_SOLE[:2], (len(uniq), 2)), np.zeros(len(uniq)))
    n, b, cnt = _lines_of_points(np.concatenate([left, right], axis=1))
    return n[inv], b[inv], cnt[inv]


# ------------------------------------------------------------------------------------------ problems
def _position_check(std):
    r = radius(3)
    return lambda u, Y: np.linalg.norm(u - Y, axis=1) / std <= r


def _fixed(check):
    return lambda u, Y: check(u)


@dataclass
class ConditionalProblem:
    """A named conditional problem: robot, target p̃(x | y), task sampler p(y), box for initialisation,
    per-sample success checks check(u, Y) per term, and where the gripper should be for each y."""

    name: str
    robot: object
    target: Target
    sampler: object
    lower: np.ndarray
    upper: np.ndarray
    checks: dict = field(default_factory=dict)
    gripper_target: object = None          # Y (N, dy) -> gripper target positions (N, 3)
    description: str = ""
    task_names: tuple = ()
    info: dict = field(default_factory=dict)
    recipe: object = None

    @property
    def dim(self):
        return self.robot.nv

    @property
    def task_dim(self):
        return self.target.task_dim

    def _rows(self, X, y):
        X = np.asarray(X, float)
        Y = np.asarray(y, float)
        if Y.ndim == 1:
            Y = Y[None]
        if Y.ndim != 2 or Y.shape[1] != self.task_dim:
            raise ValueError(f"y must have shape ({self.task_dim},) or (N, {self.task_dim}), got {np.shape(y)}")
        if Y.shape[0] == 1:
            Y = np.repeat(Y, len(X), axis=0)
        return X, Y

    def success(self, X, y):
        """(all checks pass (N,), {term: (N,) bool}) for chart points X (N, nv) at task parameters y."""
        X, Y = self._rows(X, y)
        out = self.target.evaluate_terms(X, grad=False, y=Y)
        per = {name: check(out[name][0], Y) for name, check in self.checks.items()}
        return np.all(np.stack(list(per.values())), axis=0), per

    def gripper_error(self, X, y):
        """‖gripper position − its target‖ (N,) in metres."""
        X, Y = self._rows(X, y)
        u = self.target.evaluate_terms(X, grad=False, y=Y)["gripper"][0]
        return np.linalg.norm(u - self.gripper_target(Y), axis=1)

    def at(self, y):
        """p̃(· | y) as an unconditional target (`pinvi.tasks.FixedTask`)."""
        return FixedTask(self.target, y)

    def evaluate(self, model, seed=0, n_targets=10, n=1000, n_elbo=2000):
        """Figures at `n_targets` held-out task parameters (drawn from p(y) with their own seed): success rate,
        gripper error, −ELBO of q(· | y) against p̃(· | y) (median), ms to draw n samples for a new y (median);
        the checks no sample meets at any of the targets."""
        rng = np.random.default_rng([int(np.sum(seed)), 2024])
        T = self.target.temperature
        self.target.temperature = 1.0
        try:
            Yh = self.sampler(n_targets, rng)
            rows, unmet = [], None
            for y in Yh:
                t = time.perf_counter()
                X = model.sample(y, n, rng)
                ms = 1e3 * (time.perf_counter() - t)
                ne = neg_elbo(model.at(y), self.at(y), n=n_elbo, rng=rng)
                ok, per = self.success(X, y)
                u = set(unmet_objectives(per))
                unmet = u if unmet is None else unmet & u
                rows.append((ok.mean(), self.gripper_error(X, y).mean(), ne.value, ms))
        finally:
            self.target.temperature = T
        success, err, neg, ms = (np.array(c) for c in zip(*rows))
        return {"heldout_targets": Yh.tolist(), "success_rate": float(success.mean()),
                "gripper_error_mm": 1e3 * float(err.mean()), "neg_elbo_median": float(np.median(neg)),
                "sample_ms_median": float(np.median(ms)), "unmet": sorted(unmet or ())}

    def fixed(self, y):
        """The problem at one task parameter y as an unconditional `pinvi.problems.Problem` (target `at(y)`,
        checks on u alone), e.g. for `pinvi.inference.seeding.seed_mixture` and the per-target reference fits."""
        target = self.at(y)
        Y = target.y

        def bound(check):
            return lambda u: check(u, np.repeat(Y, len(u), axis=0))
        return Problem(f"{self.name}@y", self.robot, target, self.lower, self.upper,
                       {k: bound(c) for k, c in self.checks.items()}, f"{self.description}, at y = {Y[0].tolist()}",
                       dict(self.info), recipe=reference_recipe(self.name))


def panda7c(std=0.01):
    r = load_robot("panda")
    lo, hi = PANDA7C_BOX
    g = Gaussian(0.5 * (lo + hi), std=std)
    box, box_ok = soft_box_term(r, 0.05)
    terms = [Term(FramePosition("panda_hand_tcp"), g, name="gripper"), box]

    def bind(Y):
        g.mean = Y
    target = Target(r, terms, name="panda7c", task_dim=3, bind=bind)
    return ConditionalProblem("panda7c", r, target, BoxSampler(lo, hi), r.lower.copy(), r.upper.copy(),
                              {"gripper": _position_check(std), "joint_limits": _fixed(box_ok)},
                              lambda Y: np.asarray(Y, float),
                              f"Franka Panda, panda_hand_tcp at y ~ U({lo.tolist()}, {hi.tolist()}) (σ {std}), "
                              "soft joint box (σ 0.05)", ("x", "y", "z"), recipe=conditional_recipe("panda7c"))


def talos34c():
    r = load_robot("talos")
    lo, hi = TALOS34C_BOX
    terms, checks = talos34_terms(r)
    g = terms[0].expert
    assert terms[0].name == "gripper"

    def bind(Y):
        g.mean = Y
    target = Target(r, terms, name="talos34c", task_dim=3, bind=bind)
    checks = {k: _fixed(v) for k, v in checks.items()}
    checks["gripper"] = _position_check(0.02)
    xlo, xhi = talos_box(r)
    return ConditionalProblem("talos34c", r, target, BoxSampler(lo, hi), xlo, xhi, checks,
                              lambda Y: np.asarray(Y, float),
                              f"Talos, left gripper at y ~ U({lo.tolist()}, {hi.tolist()}) (σ 0.02), feet on their "
                              "targets, CoM in the support polygon", ("x", "y", "z"),
                              {"right_arm": [r.tangent_index(f"arm_right_{i}_joint") for i in range(1, 8)]},
                              recipe=conditional_recipe("talos34c"))


def _rotation_check(std):
    limit = radius(3) * std / np.sqrt(2)

    def check(u, Y):
        _, R = foot_targets(Y)
        tr = np.sum(u * R.reshape(-1, 9), axis=1)                      # tr(R_tᵀ R)
        return np.arccos(np.clip((tr - 1) / 2, -1, 1)) <= limit
    return check


def _hull_check(std):
    def check(u, Y):
        n, b, _ = support_lines(Y)
        return np.all(np.einsum("nd,ned->ne", u, n) - b <= CDF_MARGIN * std, axis=1)
    return check


def talos34f(sole_std=0.01, rot_std=0.05, balance_std=0.01):
    from pinvi.transformations.com import CenterOfMass
    r = load_robot("talos")
    lo, hi = TALOS34F_BOX
    terms, checks = talos34_terms(r, sole_std=sole_std, rot_std=rot_std)
    by_name = {t.name: t for t in terms}
    n0, b0, _ = support_lines(np.zeros((1, 3)))
    hull = HalfPlanes(n0[0], b0[0], balance_std)
    terms = [t if t.name != "balance" else Term(CenterOfMass(rows=[0, 1]), hull, name="balance") for t in terms]
    left, left_rot = by_name["left_sole"].expert, by_name["left_sole_rot"].expert

    def bind(Y):
        pos, R = foot_targets(Y)
        left.mean = pos
        left_rot.mean = R.reshape(-1, 9)
        n, b, _ = support_lines(Y)
        hull.set(normals=n, offsets=b)
    target = Target(r, terms, name="talos34f", task_dim=3, bind=bind)
    checks = {k: _fixed(v) for k, v in checks.items()}
    checks["left_sole"] = lambda u, Y: np.linalg.norm(u - foot_targets(Y)[0], axis=1) / sole_std <= radius(3)
    checks["left_sole_rot"] = _rotation_check(rot_std)
    checks["balance"] = _hull_check(balance_std)
    xlo, xhi = talos_box(r)
    return ConditionalProblem("talos34f", r, target, BoxSampler(lo, hi), xlo, xhi, checks,
                              lambda Y: np.broadcast_to(TALOS_GRIPPER, (len(Y), 3)),
                              f"Talos, left sole target moved by (dx, dy, dyaw) ~ U({lo.tolist()}, {hi.tolist()}), "
                              "support polygon the hull of both target soles, left gripper at (0.1, 0.5, 1.0)",
                              ("dx", "dy", "dyaw"),
                              {"support_at_zero": SUPPORT}, recipe=conditional_recipe("talos34f"))


# how q(x | y) is trained on each problem: K, steps, tasks per step, samples per task and component, the share of the
# budget with the score term, the whitened step size of the components, the seeded gates' width. Chosen on 5-10
# held-out targets of seed 0 (results/conditional/comparison.md).
TRAINING = {
    "panda7c": dict(samples=4, lr=0.02),
    "talos34c": dict(samples=2, lr=0.01),
    "talos34f": dict(samples=2, lr=0.01),
}


def conditional_recipe(name):
    """Seeded start (`seed_conditional`: projected anchors, linear task response, local softmax gates of width
    0.6; the Talos start box and pull on the Talos problems), whitened Adam re-whitened every step on (c, W, L)
    (step 0.02 on Panda, 0.01 on Talos), 8 tasks a step, the score term over the first 30 % of the budget, gates
    fixed over the first 20 %, factor repair above condition 1e8; K = 50, 2000 steps."""
    t = TRAINING[name]
    start = ConditionalSeededStart(gate_width=0.6, **(TALOS_START if name.startswith("talos") else {}))
    lr = t["lr"]
    return Recipe(components=50, family="conditional_gaussian", start=start,
                  rule=WhitenedAdam(samples=t["samples"], score=0.3, lr={"c": lr, "W": lr, "chol_raw": lr}),
                  steps=2000, tasks=8, weight_freeze=0.2, max_condition=1e8,
                  note="held-out success panda7c 0.83, talos34c 0.75, talos34f 0.77 (results/conditional)")


def reference_recipe(name):
    """The per-target reference fit at one task parameter (`ConditionalProblem.fixed`): projected seeding (the
    Talos start on the Talos problems), whitened Adam relative to the starting factors (S = 10; factors 0.05,
    means 0.03, weights fixed), 1000 steps at T = 1."""
    start = SeededStart(**(TALOS_START if name.startswith("talos") else {}))
    return Recipe(components=50, start=start, steps=1000, weight_freeze=1.0,
                  rule=WhitenedAdam(samples=10, rewhiten_every=0, lr={"means": 0.03, "chol_raw": 0.05, "logits": 0.0}),
                  note="per-target reference of the conditional study")


CONDITIONAL = {"panda7c": panda7c, "talos34c": talos34c, "talos34f": talos34f}
