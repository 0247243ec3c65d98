"""Robots: a Pinocchio model with its chart x ↔ q, frames, joint box and postures.

A configuration is represented in the chart x ∈ R^nv around an origin q_ref: q = integrate(q_ref, x).
For fixed-base robots q_ref is the neutral configuration (x = q); a robot with a free-flyer root uses a
posture (Talos: `half_sitting`). The joint box on x is [lo − q_ref, hi − q_ref] (±inf where a joint has
no limit, e.g. the free-flyer).

Built-in robots (`load_robot(name)`): `planar2`, `planar10`, `bimanual5` (URDFs shipped in pinvi), `panda`
and `talos` (files of the installed example-robot-data). Any URDF: `Robot.from_urdf(...)`.
"""

import difflib
import importlib.metadata
import importlib.resources
import json
from functools import cached_property
from pathlib import Path

import numpy as np
import pinocchio as pin

from pinvi.robot import lie
from pinvi.errors import check_batch

_DATA_PACKAGE = "pinvi.robot_files"


def robot_files():
    """The folder of the robot files shipped with pinvi: the installed data package `pinvi.robot_files`, or,
    when pinvi is imported from a source checkout that was not installed (`python -m pytest` in the tree), the
    checkout's top-level `robots/` folder that the package is built from."""
    try:
        return importlib.resources.files(_DATA_PACKAGE)
    except ModuleNotFoundError:
        source = Path(__file__).resolve().parents[2] / "robots"
        if (source / "__init__.py").is_file():
            return source
        raise RuntimeError("pinvi's robot files are missing: neither the package pinvi.robot_files nor a source "
                           f"checkout's robots/ folder ({source}) was found; reinstall pinvi") from None


def erd_share_dir():
    """The `share` folder of the installed example-robot-data (holds `example-robot-data/robots`)."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError as exc:
        raise RuntimeError("example-robot-data is not installed: pip install example-robot-data") from exc
    for f in dist.files or ():
        if str(f).endswith("share/example-robot-data/package.xml"):
            return Path(dist.locate_file(f)).resolve().parents[1]
    raise RuntimeError("example-robot-data is installed but its package.xml was not found in its RECORD")


def _resolve(path):
    """Resolve 'erd:<path below robots/>', 'pinvi:<file shipped in pinvi>' or a plain file path."""
    if path is None:
        return None
    if path.startswith("erd:"):
        p = erd_share_dir() / "example-robot-data" / "robots" / path[4:]
    elif path.startswith("pinvi:"):
        p = Path(str(robot_files().joinpath(path[6:])))
    else:
        p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"robot file not found: {p}")
    return p


def builtin_robots():
    """Names of the robots shipped with pinvi (one JSON spec each in the data package)."""
    files = robot_files().iterdir()
    return sorted(f.name[:-5] for f in files if f.name.endswith(".json"))


def load_robot(name):
    """Load a built-in robot by name (see `builtin_robots()`)."""
    names = builtin_robots()
    if name not in names:
        raise KeyError(f"unknown robot {name!r}; built-in robots: {', '.join(names)}")
    spec = json.loads(robot_files().joinpath(name + ".json").read_text())
    return Robot.from_urdf(
        _resolve(spec["urdf"]), srdf=_resolve(spec.get("srdf")), free_flyer=spec.get("free_flyer", False),
        lock=spec.get("lock", ()), lock_at=spec.get("lock_at"), reference=spec.get("reference"),
        collision_urdf=_resolve(spec.get("collision_urdf")), name=name)


class Tangent:
    """dq/dx for a batch, stored by its structure: identity, free-flyer base block (N, 6, 6), or full.

    A free-flyer tangent may be given by its base twists ν = x[:, :6] (`twist`) instead of the block
    Jexp6(ν): row vectors are then composed by `lie.jexp6_vjp` and the block is formed only when needed.
    """

    def __init__(self, kind, block=None, twist=None):
        if kind not in ("identity", "free_flyer", "full"):
            raise ValueError(f"unknown tangent kind {kind!r}")
        self.kind, self._block, self.twist = kind, block, twist

    @property
    def block(self):
        if self._block is None and self.twist is not None:
            self._block = lie.jexp6(self.twist)
        return self._block

    def apply(self, Jv):
        """J_x = J_v · dq/dx for Jv of shape (N, ..., nv)."""
        if self.kind == "identity":
            return Jv
        N, nv = Jv.shape[0], Jv.shape[-1]
        if self.kind == "free_flyer":
            Jx = Jv.copy()
            if Jv.ndim == 2 and self._block is None and self.twist is not None:
                Jx[:, :6] = lie.jexp6_vjp(self.twist, Jv[:, :6])
            else:
                Jx[..., :6] = (Jv[..., :6].reshape(N, -1, 6) @ self.block).reshape(Jv.shape[:-1] + (6,))
            return Jx
        return (Jv.reshape(N, -1, nv) @ self.block).reshape(Jv.shape)

    def full_matrix(self, N, nv):
        """dq/dx as a full (N, nv, nv) array."""
        if self.kind == "full":
            return self.block
        T = np.broadcast_to(np.eye(nv), (N, nv, nv)).copy()
        if self.kind == "free_flyer":
            T[:, :6, :6] = self.block
        return T


def _close(name, valid):
    near = difflib.get_close_matches(name, valid, n=5)
    hint = f" (did you mean {', '.join(map(repr, near))}?)" if near else ""
    return f"{hint}; valid names: {', '.join(valid)}"


class Robot:
    """A Pinocchio model with the chart q = integrate(q_ref, x) and everything pinvi needs of it.

    Attributes: `model` (pin.Model), `nq`, `nv`, `q_ref` (nq,), `lower`, `upper` (nv,: the joint box on x),
    `frames` (frame names), `postures` (name → q), `tangent_names` (a name per coordinate of x).
    """

    def __init__(self, model, *, q_ref=None, postures=None, name=None, urdf=None, srdf=None,
                 package_dirs=(), free_flyer=False, lock_ids=(), q_lock=None, collision_urdf=None):
        self.model = model
        self.name = name or model.name
        self.nq, self.nv = model.nq, model.nv
        self.urdf, self.srdf, self.collision_urdf = urdf, srdf, collision_urdf
        self.package_dirs = list(package_dirs)
        self.free_flyer = free_flyer
        self._lock_ids, self._q_lock = list(lock_ids), q_lock
        self.postures = {"neutral": pin.neutral(model)}
        self.postures.update(postures or {})
        self.q_ref = np.array(pin.neutral(model) if q_ref is None else q_ref, dtype=float)
        if self.q_ref.shape != (self.nq,):
            raise ValueError(f"q_ref must have shape ({self.nq},), got {self.q_ref.shape}")
        self.frames = [f.name for f in model.frames]
        self._data = None
        self._classify_joints()
        self.lower, self.upper = self._joint_box()

    # ----------------------------------------------------------------------------------------- loading
    @classmethod
    def from_urdf(cls, urdf, srdf=None, *, free_flyer=False, lock=(), lock_at=None, reference=None,
                  package_dirs=None, collision_urdf=None, name=None):
        """Load any URDF (+ optional SRDF for postures), optionally with a free-flyer root.

        lock: joint names to remove, fixed at their value in posture `lock_at` (default: neutral).
        reference: chart origin, a posture name (default: neutral for fixed-base robots, else required).
        """
        urdf = Path(urdf)
        if not urdf.is_file():
            raise FileNotFoundError(f"URDF not found: {urdf}")
        if package_dirs is None:
            package_dirs = [str(erd_share_dir())] if "example-robot-data" in str(urdf) else [str(urdf.parent)]
        if free_flyer:
            full = pin.buildModelFromUrdf(str(urdf), pin.JointModelFreeFlyer())
        else:
            full = pin.buildModelFromUrdf(str(urdf))
        postures = {"neutral": pin.neutral(full)}
        if srdf is not None:
            pin.loadReferenceConfigurations(full, str(srdf), False)
            postures.update({e.key(): np.array(e.data()) for e in full.referenceConfigurations})
        if lock_at is not None and lock_at not in postures:
            raise KeyError(f"unknown posture {lock_at!r} for locking" + _close(lock_at, list(postures)))
        q_lock = postures[lock_at or "neutral"]
        joint_names = list(full.names)
        lock_ids = []
        for j in lock:
            if j not in joint_names:
                raise KeyError(f"cannot lock unknown joint {j!r}" + _close(j, joint_names[1:]))
            lock_ids.append(full.getJointId(j))
        model = pin.buildReducedModel(full, lock_ids, q_lock) if lock_ids else full
        reduced_postures = {"neutral": pin.neutral(model)}
        if srdf is not None:
            pin.loadReferenceConfigurations(model, str(srdf), False)
            reduced_postures.update({e.key(): np.array(e.data()) for e in model.referenceConfigurations})
        if reference is None and free_flyer:
            raise ValueError("a free-flyer robot needs a reference posture for its chart origin")
        if reference is not None and reference not in reduced_postures:
            raise KeyError(f"unknown reference posture {reference!r}" + _close(reference, list(reduced_postures)))
        return cls(model, q_ref=reduced_postures[reference or "neutral"], postures=reduced_postures,
                   name=name or urdf.stem, urdf=urdf, srdf=srdf, package_dirs=package_dirs,
                   free_flyer=free_flyer, lock_ids=lock_ids, q_lock=q_lock, collision_urdf=collision_urdf)

    def geometry_model(self, kind="collision", urdf=None):
        """The robot's GeometryModel (collision or visual) on the reduced model, built from the URDF."""
        gtype = {"collision": pin.GeometryType.COLLISION, "visual": pin.GeometryType.VISUAL}[kind]
        urdf = urdf or self.collision_urdf or self.urdf
        if urdf is None:
            raise ValueError(f"robot {self.name!r} was built without a URDF: no geometry")
        if self.free_flyer:
            full = pin.buildModelFromUrdf(str(self.urdf), pin.JointModelFreeFlyer())
        else:
            full = pin.buildModelFromUrdf(str(self.urdf))
        geom = pin.buildGeomFromUrdf(full, str(urdf), gtype, package_dirs=self.package_dirs)
        if self._lock_ids:
            _, (geom,) = pin.buildReducedModel(full, [geom], self._lock_ids, self._q_lock)
        return geom

    # ----------------------------------------------------------------------------------------- names
    def frame_id(self, name):
        """Index of frame `name`; KeyError listing the valid names otherwise."""
        try:
            return self._frame_ids[name]
        except (KeyError, TypeError):
            raise KeyError(f"robot {self.name!r} has no frame {name!r}" + _close(str(name), self.frames)) from None

    @cached_property
    def _frame_ids(self):
        ids = {}
        for i, f in enumerate(self.model.frames):
            ids.setdefault(f.name, i)          # Pinocchio's getFrameId returns the first frame of a name
        return ids

    @property
    def data(self):
        """A pin.Data of the model, created once and reused by the kinematics loops (not thread-safe: use
        one Robot per thread or process)."""
        if self._data is None:
            self._data = self.model.createData()
        return self._data

    def tangent_index(self, joint):
        """Index in x of a 1-DoF joint given by name (or an int index, checked)."""
        if isinstance(joint, (int, np.integer)):
            if not 0 <= joint < self.nv:
                raise IndexError(f"coordinate index {joint} out of range for nv = {self.nv}")
            return int(joint)
        if joint not in self.tangent_names:
            raise KeyError(f"robot {self.name!r} has no joint coordinate {joint!r}"
                           + _close(str(joint), self.tangent_names))
        return self.tangent_names.index(joint)

    @cached_property
    def actuated(self):
        """Indices in x of the 1-DoF (revolute / prismatic) joints."""
        return np.array([i for i, vs in enumerate(self._vector_space) if vs], dtype=int)

    # ----------------------------------------------------------------------------------------- chart
    def _classify_joints(self):
        """Find which chart operations can be vectorised: 1-DoF joints (q = q_ref + x) and a free-flyer root."""
        m = self.model
        self.tangent_names = [""] * self.nv
        self._vector_space = np.zeros(self.nv, bool)
        self._ff_root = False
        self._general = False
        self._q_of_v = np.full(self.nv, -1)
        for jid in range(1, m.njoints):
            j, name = m.joints[jid], m.names[jid]
            if j.nq == 1 and j.nv == 1:
                self._vector_space[j.idx_v] = True
                self._q_of_v[j.idx_v] = j.idx_q
                self.tangent_names[j.idx_v] = name
            else:
                for i in range(j.nv):
                    self.tangent_names[j.idx_v + i] = f"{name}[{i}]"
                if j.shortname() == "JointModelFreeFlyer" and j.idx_q == 0 and j.idx_v == 0:
                    self._ff_root = True
                else:
                    self._general = True

    def _joint_box(self):
        lo = np.full(self.nv, -np.inf)
        hi = np.full(self.nv, np.inf)
        iv = self.actuated
        iq = self._q_of_v[iv]
        lo[iv] = self.model.lowerPositionLimit[iq] - self.q_ref[iq]
        hi[iv] = self.model.upperPositionLimit[iq] - self.q_ref[iq]
        big = np.abs(lo) > 1e300
        lo[big] = -np.inf
        hi[np.abs(hi) > 1e300] = np.inf
        return lo, hi

    def to_q(self, X):
        """q = integrate(q_ref, x) for a batch X (N, nv): (N, nq)."""
        X = check_batch("x", X, self.nv)
        if self._general:
            return np.array([pin.integrate(self.model, self.q_ref, x) for x in X])
        Q = np.empty((X.shape[0], self.nq))
        iv = self.actuated
        Q[:, self._q_of_v[iv]] = self.q_ref[self._q_of_v[iv]] + X[:, iv]
        if self._ff_root:
            Q[:, :7] = lie.integrate_free_flyer(self.q_ref[:7], X[:, :6])
        return Q

    def to_x(self, Q):
        """x = difference(q_ref, q) for a batch Q (N, nq): (N, nv)."""
        Q = check_batch("q", Q, self.nq)
        return np.array([pin.difference(self.model, self.q_ref, q) for q in Q])

    def chart_jacobian_block(self, X):
        """The non-trivial part of dq/dx = dIntegrate(q_ref, x, ARG1), as (kind, array).

        ("identity", None) for vector-space robots; ("free_flyer", (N, 6, 6)) Jexp6 blocks of the base;
        ("full", (N, nv, nv)) in general.
        """
        if self._general:
            return "full", np.array([pin.dIntegrate(self.model, self.q_ref, x, pin.ARG1) for x in X])
        if self._ff_root:
            return "free_flyer", lie.jexp6(X[:, :6])
        return "identity", None

    def chart_tangent(self, X):
        """dq/dx as a `kinematics.Tangent` (a free-flyer's Jexp6 blocks formed lazily from x[:, :6])."""
        if self._ff_root and not self._general:
            return Tangent("free_flyer", twist=np.array(X[:, :6]))
        return Tangent(*self.chart_jacobian_block(X))

    def posture_x(self, name):
        """Chart coordinates of a posture."""
        if name not in self.postures:
            raise KeyError(f"robot {self.name!r} has no posture {name!r}" + _close(name, list(self.postures)))
        return pin.difference(self.model, self.q_ref, self.postures[name])

    def __repr__(self):
        return f"Robot({self.name!r}, nq={self.nq}, nv={self.nv}, free_flyer={self.free_flyer})"
