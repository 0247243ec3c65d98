"""Robots: a Pinocchio model with its chart x ↔ q, frames, joint box and postures.

A configuration is represented in the chart x ∈ R^nv around an origin q_ref: q = integrate(q_ref, x).
For fixed-base robots q_ref is the neutral configuration (x = q); a robot with a free-flyer root uses a
posture (Talos: `half_sitting`). The joint box on x is [lo − q_ref, hi − q_ref] (±inf where a joint has
no limit, e.g. the free-flyer).

Built-in robots (`load_robot(name)`): `planar2`, `planar10`, `bimanual5` (URDFs shipped in pinvi), `panda`,
`talos`, `ur5` and `g1` (files of the installed example-robot-data). Any URDF: `Robot.from_urdf(...)`; a robot
spec (the JSON of a built-in robot, or any file of the same keys, `ROBOT_KEYS`): `Robot.from_spec(...)`.

Loading options for any robot (`from_urdf`): postures as arrays or {joint: value} dicts (`postures=`), the chart
origin as a posture name, an array or a dict (`reference=`), extra frames at fixed offsets from a link
(`frames=`), mesh package folders found from the URDF's `package://NAME/...` references (the folder above a
folder named NAME, or one that holds NAME) or given (`package_dirs=`), and the self-collision pair filter that a
`CollisionDistance(self_collision=True)` applies (`self_collision=`: drop adjacent links, drop pairs already
in contact at the reference posture, exclude listed pairs) when the robot has no SRDF that says it.
"""

import difflib
import importlib.metadata
import re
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


def _resolve(path, base=None, folder=False):
    """Resolve 'erd:<path below robots/>', 'pinvi:<file shipped in pinvi>' or a plain path (relative paths
    against `base`, the folder of the spec file that names them)."""
    if path is None:
        return None
    if not isinstance(path, (str, Path)):
        raise ValueError(f"a robot file must be given as a path string, got {path!r}")
    path = str(path)
    if path.startswith("erd:"):
        p = erd_share_dir() / "example-robot-data" / "robots" / path[4:]
    elif path.startswith("pinvi:"):
        p = Path(str(robot_files().joinpath(path[6:])))
    else:
        p = Path(path).expanduser()
        if not p.is_absolute() and base is not None:
            p = Path(base) / p
    if not (p.is_dir() if folder else p.is_file()):
        raise FileNotFoundError(f"robot {'folder' if folder else 'file'} not found: {p}")
    return p


def package_dirs_for(urdf):
    """The folders Pinocchio must search for the meshes of `urdf`: for every `package://NAME/...` the URDF
    names, the folder above the nearest enclosing folder named NAME, or the nearest enclosing folder that holds
    a folder NAME; then example-robot-data's `share` for a URDF inside it, and the URDF's own folder."""
    urdf = Path(urdf).resolve()
    try:
        text = urdf.read_text(errors="replace")
    except OSError:
        text = ""
    dirs = []
    for name in dict.fromkeys(re.findall(r"package://([^/\"'\s]+)/", text)):
        for folder in urdf.parents:
            if folder.name == name:
                dirs.append(folder.parent)
                break
            if (folder / name).is_dir():
                dirs.append(folder)
                break
    if "example-robot-data" in str(urdf):
        dirs.append(erd_share_dir())
    dirs.append(urdf.parent)
    return [str(d) for d in dict.fromkeys(dirs)]


# the keys of a robot spec (a built-in robot's JSON file or any robot spec file; `Robot.from_spec`)
ROBOT_KEYS = ("urdf", "srdf", "collision_urdf", "free_flyer", "lock", "lock_at", "reference", "postures", "frames",
              "package_dirs", "self_collision", "description", "name")


def builtin_robots():
    """Names of the robots shipped with pinvi (one JSON spec each in the data package)."""
    files = robot_files().iterdir()
    return sorted(f.name[:-5] for f in files if f.name.endswith(".json"))


def builtin_spec(name):
    """The JSON spec of a built-in robot (a dict: `ROBOT_KEYS`, and for some a problem: `experts`, ...)."""
    names = builtin_robots()
    if name not in names:
        raise KeyError(f"unknown robot {name!r}; built-in robots: {', '.join(names)}")
    return json.loads(robot_files().joinpath(name + ".json").read_text())


def load_robot(name):
    """Load a built-in robot by name (see `builtin_robots()`)."""
    spec = builtin_spec(name)
    return Robot.from_spec({k: v for k, v in spec.items() if k in ROBOT_KEYS}, name=name)


def _as_pairs(name, pairs):
    out = []
    for p in pairs or ():
        if isinstance(p, str) or len(p) != 2 or not all(isinstance(a, str) for a in p):
            raise ValueError(f"{name} must be pairs of link or geometry names, got {p!r}")
        out.append((p[0], p[1]))
    return out


def collision_filter(options):
    """The self-collision pair filter of a robot, checked: {"adjacent": bool (drop pairs of geometries on
    parent/child links), "touching": None or a distance in metres (drop pairs closer than it at the reference
    posture: permanently overlapping or touching parts), "exclude": [(a, b), ...] (link or geometry names)}."""
    options = dict(options or {})
    unknown = sorted(set(options) - {"adjacent", "touching", "exclude"})
    if unknown:
        raise ValueError(f"unknown self_collision option(s) {unknown}; options: adjacent, touching, exclude")
    adjacent = options.get("adjacent", False)
    if not isinstance(adjacent, (bool, np.bool_)):
        raise ValueError(f"self_collision adjacent must be true or false, got {adjacent!r}")
    touching = options.get("touching")
    if touching is not None:
        if isinstance(touching, bool) or not isinstance(touching, (int, float)) or not np.isfinite(touching):
            raise ValueError(f"self_collision touching must be a distance in metres (or None), got {touching!r}")
        touching = float(touching)
    return {"adjacent": bool(adjacent), "touching": touching, "exclude": _as_pairs("self_collision exclude",
                                                                                   options.get("exclude"))}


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


def read_spec_file(path):
    """A spec file (JSON, or YAML when PyYAML is installed) as a dict; FileNotFoundError / ValueError naming the
    file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"spec file not found: {path}")
    text = path.read_text()
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            try:
                import yaml
            except ImportError:
                raise ValueError(f"{path}: reading YAML needs PyYAML (pip install pyyaml); or write the spec "
                                 "as JSON") from None
            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except ValueError as exc:
        if str(exc).startswith(str(path)):
            raise
        raise ValueError(f"{path} is not a valid spec file: {exc}") from None
    except Exception as exc:                       # yaml.YAMLError
        raise ValueError(f"{path} is not a valid spec file: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path} must hold a mapping of spec keys, got {type(data).__name__}")
    return data


def _posture_q(full, value, what, lock=()):
    """(q, on_reduced) for a posture given as an array (of the full model's nq: on_reduced False; of the reduced
    model's nq when joints are locked: True) or a dict {joint name: value} (on the full model)."""
    if isinstance(value, dict):
        q = pin.neutral(full)
        names = list(full.names)
        for joint, v in value.items():
            if joint not in names or joint == "universe":
                raise KeyError(f"{what}: unknown joint {joint!r}" + _close(str(joint), names[1:]))
            j = full.joints[full.getJointId(joint)]
            a = np.atleast_1d(np.asarray(v, dtype=float))
            if a.shape != (j.nq,) or not np.all(np.isfinite(a)):
                raise ValueError(f"{what}: joint {joint!r} takes {j.nq} finite value(s), got {v!r}")
            if j.shortname() == "JointModelFreeFlyer":
                n = np.linalg.norm(a[3:])
                if not n > 0:
                    raise ValueError(f"{what}: joint {joint!r} needs a non-zero quaternion (qx, qy, qz, qw)")
                a = np.r_[a[:3], a[3:] / n]
            q[j.idx_q:j.idx_q + j.nq] = a
        return q, False
    q = np.asarray(value, dtype=float)
    n_locked = sum(full.joints[full.getJointId(j)].nq for j in lock if j in list(full.names))
    sizes = [full.nq] + ([full.nq - n_locked] if lock else [])
    if q.ndim != 1 or q.shape[0] not in sizes or not np.all(np.isfinite(q)):
        raise ValueError(f"{what} must be a dict {{joint: value}} or a finite array of size "
                         f"{' or '.join(map(str, sizes))} (nq), got shape {q.shape}")
    return q, q.shape[0] != full.nq


def _reduce_q(full, model, q):
    """The configuration of the reduced `model` (joints matched by name) of a full-model configuration q."""
    out = pin.neutral(model)
    for jid in range(1, model.njoints):
        j, f = model.joints[jid], full.joints[full.getJointId(model.names[jid])]
        out[j.idx_q:j.idx_q + j.nq] = q[f.idx_q:f.idx_q + f.nq]
    return out


def _add_frame(model, name, spec):
    """Add an operational frame `name` at a fixed placement in a parent frame (spec: parent, translation,
    rotation or rpy)."""
    if not isinstance(spec, dict) or "parent" not in spec:
        raise ValueError(f"frame {name!r} needs a dict with 'parent' (a frame or link name), got {spec!r}")
    unknown = sorted(set(spec) - {"parent", "translation", "rotation", "rpy"})
    if unknown:
        raise ValueError(f"frame {name!r}: unknown key(s) {unknown}; keys: parent, translation, rotation, rpy")
    names = [f.name for f in model.frames]
    if name in names:
        raise ValueError(f"frame {name!r} already exists in the model")
    parent = spec["parent"]
    if parent not in names:
        raise KeyError(f"frame {name!r}: unknown parent frame {parent!r}" + _close(str(parent), names))
    t = np.asarray(spec.get("translation", [0.0, 0.0, 0.0]), dtype=float)
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise ValueError(f"frame {name!r}: translation must be 3 finite numbers, got {spec.get('translation')!r}")
    if "rotation" in spec and "rpy" in spec:
        raise ValueError(f"frame {name!r}: give rotation or rpy, not both")
    if "rpy" in spec:
        rpy = np.asarray(spec["rpy"], dtype=float)
        if rpy.shape != (3,) or not np.all(np.isfinite(rpy)):
            raise ValueError(f"frame {name!r}: rpy must be 3 finite numbers, got {spec['rpy']!r}")
        R = pin.rpy.rpyToMatrix(*rpy)
    else:
        R = np.asarray(spec.get("rotation", np.eye(3)), dtype=float)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)) or np.max(np.abs(R.T @ R - np.eye(3))) > 1e-6 \
                or np.linalg.det(R) <= 0:
            raise ValueError(f"frame {name!r}: rotation must be a 3x3 rotation matrix")
    fid = model.getFrameId(parent)
    pf = model.frames[fid]
    placement = pf.placement * pin.SE3(R, t)
    model.addFrame(pin.Frame(name, pf.parentJoint, fid, placement, pin.FrameType.OP_FRAME))


class Robot:
    """A Pinocchio model with the chart q = integrate(q_ref, x) and everything pinvi needs of it.

    Attributes: `model` (pin.Model), `nq`, `nv`, `q_ref` (nq,), `lower`, `upper` (nv,: the joint box on x),
    `frames` (frame names), `postures` (name → q), `tangent_names` (a name per coordinate of x).
    """

    def __init__(self, model, *, q_ref=None, postures=None, name=None, urdf=None, srdf=None,
                 package_dirs=(), free_flyer=False, lock_ids=(), q_lock=None, collision_urdf=None,
                 self_collision=None, description=""):
        self.model = model
        self.collision_filter = collision_filter(self_collision)
        self.description = description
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
                  package_dirs=None, collision_urdf=None, name=None, postures=None, frames=None,
                  self_collision=None, description=""):
        """Load any URDF (+ optional SRDF for postures and disabled collision pairs), optionally with a
        free-flyer root.

        lock: joint names to remove, fixed at their value in posture `lock_at` (default: neutral).
        postures: more postures, {name: q (an array of the full model's nq, or of the reduced model's) or a dict
            {joint name: value (a number for a 1-DoF joint, a list of its nq values otherwise; the free-flyer is
            "root_joint": [x, y, z, qx, qy, qz, qw]; unnamed joints stay neutral)}}.
        reference: the chart origin: a posture name, or a posture itself (an array or a dict, as in
            `postures`; it is then also the posture "reference"). Default: neutral for a fixed-base robot; a
            free-flyer needs one.
        frames: extra frames {name: {"parent": a frame or link name, "translation": [x, y, z] (default 0),
            "rotation": a 3x3 matrix or "rpy": [r, p, y] (default identity)}}, placed in the parent frame.
        package_dirs: folders searched for `package://` meshes, before those found from the URDF
            (`package_dirs_for`).
        self_collision: the pair filter of self-collision distances (`collision_filter`): {"adjacent": true,
            "touching": 0.0, "exclude": [[link_a, link_b], ...]}; applied on top of the SRDF's disabled pairs.
        """
        urdf = Path(urdf)
        if not urdf.is_file():
            raise FileNotFoundError(f"URDF not found: {urdf}")
        found = package_dirs_for(urdf)
        if package_dirs is None:
            package_dirs = found
        else:
            if isinstance(package_dirs, (str, Path)):
                package_dirs = [package_dirs]
            package_dirs = [str(d) for d in dict.fromkeys([str(d) for d in package_dirs] + found)]
        if free_flyer:
            full = pin.buildModelFromUrdf(str(urdf), pin.JointModelFreeFlyer())
        else:
            full = pin.buildModelFromUrdf(str(urdf))
        given = {}
        if postures is not None:
            if not isinstance(postures, dict):
                raise ValueError(f"postures must be a dict {{name: posture}}, got {type(postures).__name__}")
            given.update(postures)
        if reference is not None and not isinstance(reference, str):
            given["reference"] = reference
            reference = "reference"
        full_postures = {"neutral": pin.neutral(full)}
        if srdf is not None:
            pin.loadReferenceConfigurations(full, str(srdf), False)
            full_postures.update({e.key(): np.array(e.data()) for e in full.referenceConfigurations})
        reduced_given = {}
        for pname, value in given.items():
            q, on_reduced = _posture_q(full, value, f"posture {pname!r}", lock)
            if on_reduced:
                reduced_given[pname] = q
            else:
                full_postures[pname] = q
        if lock_at is not None and lock_at not in full_postures:
            raise KeyError(f"unknown posture {lock_at!r} for locking" + _close(lock_at, list(full_postures)))
        q_lock = full_postures[lock_at or "neutral"]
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
        for pname in given:
            reduced_postures[pname] = reduced_given[pname] if pname in reduced_given else \
                _reduce_q(full, model, full_postures[pname])
        if reference is None and free_flyer:
            raise ValueError("a free-flyer robot needs a reference posture for its chart origin: give reference= "
                             "a posture name, a configuration q or a dict {joint: value}")
        if reference is not None and reference not in reduced_postures:
            raise KeyError(f"unknown reference posture {reference!r}" + _close(reference, list(reduced_postures)))
        for fname, fspec in (frames or {}).items():
            _add_frame(model, fname, fspec)
        return cls(model, q_ref=reduced_postures[reference or "neutral"], postures=reduced_postures,
                   name=name or urdf.stem, urdf=urdf, srdf=srdf, package_dirs=package_dirs,
                   free_flyer=free_flyer, lock_ids=lock_ids, q_lock=q_lock, collision_urdf=collision_urdf,
                   self_collision=self_collision, description=description)

    @classmethod
    def from_spec(cls, spec, base=None, name=None):
        """A robot from a spec: a dict of `ROBOT_KEYS` (the format of the built-in robots' JSON files) or the
        path of a JSON (or YAML) file holding one (its other keys, e.g. a problem's `experts`, are ignored
        here). File names may be 'erd:<path below example-robot-data/robots>', 'pinvi:<file shipped in pinvi>',
        absolute, or relative to the spec file's folder (`base`)."""
        if isinstance(spec, (str, Path)):
            path = Path(spec)
            spec = read_spec_file(path)
            base = path.parent if base is None else base
            name = name or spec.get("name") or path.stem
            spec = {k: v for k, v in spec.items() if k in ROBOT_KEYS}
        if not isinstance(spec, dict):
            raise ValueError(f"a robot spec must be a dict or a file path, got {type(spec).__name__}")
        unknown = sorted(set(spec) - set(ROBOT_KEYS))
        if unknown:
            raise ValueError(f"unknown robot spec key(s) {unknown}; keys: {', '.join(ROBOT_KEYS)}")
        if "urdf" not in spec:
            raise ValueError("a robot spec needs 'urdf' (the robot's URDF file)")
        dirs = spec.get("package_dirs")
        if isinstance(dirs, str):
            dirs = [dirs]
        dirs = None if dirs is None else [str(_resolve(d, base, folder=True)) for d in dirs]
        return cls.from_urdf(
            _resolve(spec["urdf"], base), srdf=_resolve(spec.get("srdf"), base),
            free_flyer=bool(spec.get("free_flyer", False)), lock=spec.get("lock", ()), lock_at=spec.get("lock_at"),
            reference=spec.get("reference"), collision_urdf=_resolve(spec.get("collision_urdf"), base),
            package_dirs=dirs, postures=spec.get("postures"), frames=spec.get("frames"),
            self_collision=spec.get("self_collision"), description=spec.get("description", ""),
            name=name or spec.get("name"))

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
        try:
            geom = pin.buildGeomFromUrdf(full, str(urdf), gtype, package_dirs=self.package_dirs)
        except ValueError as exc:                     # e.g. a mesh that no package folder holds
            raise FileNotFoundError(f"robot {self.name!r}: the {kind} geometry of {urdf} could not be built "
                                    f"({str(exc).strip().splitlines()[-1]}); searched the package folders "
                                    f"{self.package_dirs}: give package_dirs=") from None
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

    def joint_limits(self, joints=None):
        """(lower, upper) of the chart coordinates that `JointCoordinates(joints)` returns (default: the 1-DoF
        joints, in model order), so that a joint-limit expert needs no indexing: e.g.
        `Term(JointCoordinates(), SoftBox(*robot.joint_limits(), 0.05))` (on a free-flyer too, whose base has
        no limits); joints: names or indices of 1-DoF coordinates."""
        idx = self.actuated if joints is None else np.array([self.tangent_index(j) for j in joints], dtype=int)
        return self.lower[idx].copy(), self.upper[idx].copy()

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
        """q = integrate(q_ref, x) for a batch X (N, nv): (N, nq). A free-flyer base goes through Pinocchio's
        `integrate` for up to 8 rows and a NumPy formula beyond, which can differ in the last bit: a decision that
        must not depend on the batch (a state's validity) maps state by state, as `PathValidity` does."""
        X = check_batch("x", X, self.nv)
        if self._general or X.shape[0] <= 8:        # a few rows: Pinocchio's integrate (the NumPy one costs 0.3 ms)
            return np.array([pin.integrate(self.model, self.q_ref, x) for x in X]).reshape(-1, self.nq)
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
