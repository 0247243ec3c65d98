"""The distribution in 3-D: a robot's meshes at sampled configurations, in the browser (viser) or as a still image.

    import pinvi
    v = pinvi.show("pinvi-out/talos34/model.npz")     # serves http://127.0.0.1:8080 (problem from the file)
    v.set_sample(3); v.close()
    pinvi.viewer.still(problem, model, "talos.png")   # a PNG for reports, no browser

The viewer is viser (PyPI `viser`), through Pinocchio's `pinocchio.visualize.ViserVisualizer`, rather than meshcat:
viser has GUI controls whose callbacks run in Python (the sample slider, play, ghosts, and the task parameter y
of a conditional model, whose change draws new samples), instanced meshes for the ghosts, and it serves its own
bundled client from the Python process (no CDN, no separate ZMQ server), so it works offline.

What is drawn (`Scene`):
* N samples of the model (conditional: of q(x | y) at the current y): the current one with the robot's visual
  meshes (the slider, or play), all of them as transparent ghosts of the collision geometry's convex hulls,
  blue when the sample passes every success check of the problem and red when it fails one;
* the experts' targets: the mean of every Gaussian on a frame position (orange spheres), the support polygon of a
  balance expert (green, on the ground), the obstacles of collision experts (grey), the current sample's centre
  of mass (black);
* a text panel with the current sample's checks.
"""

import threading
import time

import numpy as np

__all__ = ["Scene", "Viewer", "show", "still", "markers", "problem_for_model"]

OK_COLOUR = (60, 120, 220)
FAIL_COLOUR = (220, 50, 40)
TARGET_COLOUR = (255, 140, 0)
SUPPORT_COLOUR = (40, 170, 70)
OBSTACLE_COLOUR = (150, 150, 150)


# ------------------------------------------------------------------------------------------ what to draw
def _polygon_of_half_planes(normals, offsets):
    """Vertices (V, 2), counter-clockwise, of {u: n_e·u ≤ b_e} (a bounded convex polygon)."""
    from scipy.spatial import ConvexHull
    n, b = np.asarray(normals, float), np.asarray(offsets, float)
    pts = []
    for i in range(len(n)):
        for j in range(i + 1, len(n)):
            A = np.array([n[i], n[j]])
            if abs(np.linalg.det(A)) < 1e-12:
                continue
            p = np.linalg.solve(A, [b[i], b[j]])
            if np.all(n @ p <= b + 1e-9):
                pts.append(p)
    P = np.unique(np.round(np.array(pts), 12), axis=0)
    return P[ConvexHull(P).vertices] if len(P) >= 3 else P


def markers(problem, y=None):
    """The experts' targets of a problem (at task parameter y for a conditional one): {"points": [(name, (3,))],
    "polygons": [(name, (V, 3) on the ground)], "obstacles": [Obstacle]}."""
    from pinvi.experts import ConvexPolygon, Gaussian, HalfPlanes
    from pinvi.experts.maximum import BestOf
    from pinvi.transformations.collision import CollisionDistance
    from pinvi.transformations.com import CenterOfMass
    from pinvi.transformations.frames import FramePosition
    target = problem.target
    if y is not None and getattr(target, "bind", None) is not None:
        target.bind(np.asarray(y, float).reshape(1, -1))
    out = {"points": [], "polygons": [], "obstacles": []}
    for term in target.terms:
        T, e = term.transformation, term.expert
        if isinstance(T, FramePosition) and len(T.rows) >= 2:
            experts = e.experts if isinstance(e, BestOf) else [e]
            for k, g in enumerate(experts):
                if isinstance(g, Gaussian):
                    p = np.zeros(3)
                    p[np.asarray(T.rows)] = np.asarray(g.mean, float).reshape(-1, len(T.rows))[0]
                    out["points"].append((term.name if len(experts) == 1 else f"{term.name}_{k}", p))
        elif isinstance(T, CenterOfMass) and isinstance(e, (ConvexPolygon, HalfPlanes)):
            if isinstance(e, ConvexPolygon):
                V = np.asarray(e.vertices, float).reshape(-1, *np.shape(e.vertices)[-2:])[0]
            else:
                V = _polygon_of_half_planes(np.asarray(e.normals).reshape(-1, *np.shape(e.normals)[-2:])[0],
                                            np.asarray(e.offsets).reshape(-1, np.shape(e.offsets)[-1])[0])
            out["polygons"].append((term.name, np.c_[V, np.zeros(len(V))]))
        elif isinstance(T, CollisionDistance):
            out["obstacles"].extend(T.obstacles)
    return out


def problem_for_model(model, problem=None):
    """The problem a model file belongs to: `problem` (a problem, a name or a spec path) or the model's `problem`
    metadata; ValueError if neither says."""
    from pinvi.problems.spec import resolve_problem
    if problem is None:
        problem = (getattr(model, "metadata", None) or {}).get("problem")
        if problem is None:
            raise ValueError("the model file names no problem (metadata 'problem'): give the problem")
    if isinstance(problem, str):
        return resolve_problem(problem)
    return problem


class Scene:
    """N samples of a model with their success flags, and the problem's markers (see the module docstring)."""

    def __init__(self, problem, model, n=20, seed=0, y=None):
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"n (samples) must be a positive integer, got {n!r}")
        self.problem, self.model, self.n, self.seed = problem, model, int(n), seed
        self.robot = problem.robot
        if model.dim != self.robot.nv:
            raise ValueError(f"the model has dimension {model.dim} but the problem's robot has nv = {self.robot.nv}")
        self.conditional = hasattr(problem, "sampler") and getattr(model, "family", "") == "conditional_gaussian"
        if self.conditional and y is None:
            y = self.default_y()
        self.resample(y)

    def default_y(self):
        s = self.problem.sampler
        if hasattr(s, "lower") and hasattr(s, "upper"):
            return 0.5 * (np.asarray(s.lower, float) + np.asarray(s.upper, float))
        return np.asarray(s(1, np.random.default_rng(self.seed))[0], float)

    def y_bounds(self):
        s = self.problem.sampler
        if hasattr(s, "lower") and hasattr(s, "upper"):
            return np.asarray(s.lower, float), np.asarray(s.upper, float)
        Y = s(256, np.random.default_rng(self.seed))
        return Y.min(axis=0), Y.max(axis=0)

    def resample(self, y=None):
        """Draw the N samples again (at task parameter y for a conditional model) and their checks."""
        rng = np.random.default_rng(self.seed)
        if self.conditional:
            y = np.asarray(self.default_y() if y is None else y, float).reshape(-1)
            if y.shape != (self.problem.task_dim,):
                raise ValueError(f"y must have {self.problem.task_dim} entries, got {y.shape}")
            self.y = y
            self.X = self.model.sample(y, self.n, rng)
            self.ok, self.per = self.problem.success(self.X, y)
        else:
            if y is not None:
                raise ValueError("y is for a conditional model")
            self.y = None
            self.X = self.model.sample(self.n, rng)
            self.ok, self.per = self.problem.success(self.X)
        self.Q = self.robot.to_q(self.X)
        self.markers = markers(self.problem, self.y)
        return self

    def failed_checks(self, i):
        return [k for k, v in self.per.items() if not v[i]]

    def com(self, i):
        import pinocchio as pin
        m = self.robot.model
        return pin.centerOfMass(m, m.createData(), self.Q[i])

    def placements(self, gmodel):
        """World placements of every geometry at every sample: positions (N, G, 3), rotations (N, G, 3, 3)."""
        import pinocchio as pin
        m = self.robot.model
        d, gd = m.createData(), pin.GeometryData(gmodel)
        P = np.empty((self.n, gmodel.ngeoms, 3))
        R = np.empty((self.n, gmodel.ngeoms, 3, 3))
        for s, q in enumerate(self.Q):
            pin.updateGeometryPlacements(m, d, gmodel, gd, q)
            for g in range(gmodel.ngeoms):
                P[s, g], R[s, g] = gd.oMg[g].translation, gd.oMg[g].rotation
        return P, R

    def extent(self):
        """(centre (3,), radius) of the robot's joints over the samples, for the camera."""
        import pinocchio as pin
        m = self.robot.model
        d = m.createData()
        pts = []
        for q in self.Q:
            pin.forwardKinematics(m, d, q)
            pts.extend(d.oMi[j].translation for j in range(1, m.njoints))
        pts = np.array(pts + [p for _, p in self.markers["points"]])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        return 0.5 * (lo + hi), max(0.5 * float(np.linalg.norm(hi - lo)), 0.2)


def _hull_meshes(robot):
    """(vertices (V, 3), faces (F, 3)) per collision geometry, from the prepared convex hulls (coal), and the
    GeometryModel they belong to."""
    import coal
    from pinvi.transformations.collision import robot_geometry
    base = robot_geometry(robot)
    meshes = []
    for o in base.gmodel.geometryObjects:
        g = o.geometry
        if isinstance(g, coal.ConvexBase):
            V = np.array(g.points(), float).reshape(-1, 3)
            F = np.array([[g.polygons(k)[i] for i in range(3)] for k in range(g.num_polygons)], dtype=np.int64)
        else:
            V, F = _primitive(g)
        meshes.append((V, F))
    return base.gmodel, meshes


def _primitive(g):
    import coal
    import trimesh
    if isinstance(g, coal.Box):
        m = trimesh.creation.box(extents=2 * np.asarray(g.halfSide))
    elif isinstance(g, coal.Sphere):
        m = trimesh.creation.icosphere(subdivisions=2, radius=g.radius)
    elif isinstance(g, coal.Capsule):
        m = trimesh.creation.capsule(height=2 * g.halfLength, radius=g.radius)
    elif isinstance(g, coal.Cylinder):
        m = trimesh.creation.cylinder(radius=g.radius, height=2 * g.halfLength)
    elif isinstance(g, coal.BVHModelBase):
        V = np.array(g.vertices(), float).reshape(-1, 3)
        F = np.array([[t[i] for i in range(3)] for t in (g.tri_indices(k) for k in range(g.num_tris))])
        return V, F
    else:
        m = trimesh.creation.icosphere(subdivisions=1, radius=0.01)
    return np.asarray(m.vertices), np.asarray(m.faces)


def _visualizer_class():
    """Pinocchio's ViserVisualizer, drawing a mesh from the geometry Pinocchio already loaded (coal's BVH, read by
    assimp) when trimesh cannot read its file (e.g. COLLADA .dae without pycollada installed)."""
    from pinocchio.visualize import ViserVisualizer

    class Visualizer(ViserVisualizer):
        def loadViewerGeometryObject(self, geometry_object, prefix="", color=None):
            try:
                return super().loadViewerGeometryObject(geometry_object, prefix, color)
            except (ImportError, ValueError, RuntimeError, OSError):
                import coal
                if not isinstance(geometry_object.geometry, (coal.BVHModelBase, coal.ConvexBase)):
                    raise
            name = f"{prefix}/{geometry_object.name}" if prefix else geometry_object.name
            V, F = _primitive(geometry_object.geometry) if isinstance(geometry_object.geometry, coal.BVHModelBase) \
                else (np.array(geometry_object.geometry.points(), float).reshape(-1, 3), None)
            rgba = np.asarray(color if color is not None else geometry_object.meshColor, float)
            if np.allclose(rgba[:3], 0.9) or np.allclose(rgba[:3], 0.0):        # URDF without a material
                rgba = np.r_[0.75, 0.75, 0.78, rgba[3] if rgba[3] > 0 else 1.0]
            self.frames[name] = self.viewer.scene.add_mesh_simple(
                name, V.astype(np.float32), F.astype(np.uint32), color=tuple(rgba[:3]), opacity=float(rgba[3]))
            return None

    return Visualizer


def _wxyz(R):
    import pinocchio as pin
    return pin.Quaternion(R).coeffs()[[3, 0, 1, 2]]


# ------------------------------------------------------------------------------------------ browser
class Viewer:
    """A viser server showing a `Scene` (see the module docstring); `url`, `set_sample(i)`, `set_y(y)`,
    `close()`. The GUI: the sample slider, play, ghosts on/off and their opacity, y (conditional models)."""

    def __init__(self, scene, *, host="127.0.0.1", port=8080, ghosts=True, opacity=0.18, play_interval=0.6):
        import viser
        self.scene, self.opacity = scene, float(opacity)
        self._lock = threading.RLock()
        self._closed = threading.Event()
        robot = scene.robot
        self.server = viser.ViserServer(host=host, port=int(port), verbose=False)
        self.host, self.port = host, self.server.get_port()
        self.server.gui.configure_theme(show_logo=False, show_share_button=False, control_width="medium")
        self.server.scene.set_up_direction("+z")
        try:
            collision = robot.geometry_model("collision")
        except (ValueError, FileNotFoundError):
            collision = None
        visual = robot.geometry_model("visual")
        if visual.ngeoms == 0 and collision is not None:
            visual = collision
        self.viz = _visualizer_class()(robot.model, collision, visual)
        self.viz.initViewer(viewer=self.server)
        self.viz.loadViewerModel(rootNodeName="robot")
        self.server.scene.add_grid("/ground", width=4.0, height=4.0, cell_size=0.25, position=(0.0, 0.0, 0.0),
                                   plane="xy", cell_color=(200, 200, 200), section_color=(170, 170, 170))
        self._ghost_handles = []
        self._marker_handles = []
        self._ghost_model = None
        try:
            self._ghost_model, self._ghost_meshes = _hull_meshes(robot)
        except (ValueError, FileNotFoundError):
            self._ghost_meshes = []
        centre, radius = scene.extent()
        cam = self.server.initial_camera
        cam.look_at = tuple(centre)
        cam.position = tuple(centre + radius * np.array([2.2, 1.6, 1.0]))
        self._gui(ghosts, play_interval)
        self._draw_samples()

    # -------------------------------------------------------------------------------------- GUI
    def _gui(self, ghosts, play_interval):
        gui, sc = self.server.gui, self.scene
        self.status = gui.add_markdown("")
        self.slider = gui.add_slider("sample", min=0, max=max(sc.n - 1, 1), step=1, initial_value=0,
                                     disabled=sc.n == 1)
        self.play = gui.add_checkbox("play", initial_value=False)
        self.ghosts = gui.add_checkbox("ghosts", initial_value=bool(ghosts))
        self.ghost_opacity = gui.add_slider("ghost opacity", min=0.02, max=0.8, step=0.02, initial_value=self.opacity)
        self.slider.on_update(lambda _: self._show(int(self.slider.value)))
        self.ghosts.on_update(lambda _: self._set_ghosts_visible(self.ghosts.value))
        self.ghost_opacity.on_update(lambda _: self._set_opacity(self.ghost_opacity.value))
        self.y_inputs = []
        if sc.conditional:
            lo, hi = sc.y_bounds()
            names = getattr(sc.problem, "task_names", ()) or [f"y{i}" for i in range(len(lo))]
            folder = gui.add_folder("task parameter y (new samples)")
            with folder:
                for k in range(len(lo)):
                    step = float(hi[k] - lo[k]) / 100 or 0.01
                    s = gui.add_slider(str(names[k]), min=float(lo[k]), max=float(hi[k]), step=step,
                                       initial_value=float(sc.y[k]))
                    s.on_update(lambda _: self.set_y([float(h.value) for h in self.y_inputs]))
                    self.y_inputs.append(s)
        self._player = threading.Thread(target=self._play_loop, args=(float(play_interval),), daemon=True)
        self._player.start()

    def _play_loop(self, interval):
        while not self._closed.wait(interval):
            if self.play.value and self.scene.n > 1:
                self.slider.value = (int(self.slider.value) + 1) % self.scene.n     # runs the slider's callback

    # -------------------------------------------------------------------------------------- drawing
    def _draw_samples(self):
        with self._lock:
            for h in self._ghost_handles + self._marker_handles:
                h.remove()
            self._ghost_handles, self._marker_handles = [], []
            sc = self.scene
            colours = np.array([OK_COLOUR if ok else FAIL_COLOUR for ok in sc.ok], dtype=np.uint8)
            if self._ghost_model is not None and self._ghost_meshes:
                P, R = sc.placements(self._ghost_model)
                for g, (V, F) in enumerate(self._ghost_meshes):
                    wxyz = np.array([_wxyz(R[s, g]) for s in range(sc.n)])
                    h = self.server.scene.add_batched_meshes_simple(
                        f"/ghosts/{g}", V.astype(np.float32), F.astype(np.uint32), batched_wxyzs=wxyz,
                        batched_positions=P[:, g], batched_colors=colours, opacity=self.opacity,
                        cast_shadow=False, receive_shadow=False, visible=bool(self.ghosts.value), lod="off")
                    self._ghost_handles.append(h)
            m = sc.markers
            for k, (name, p) in enumerate(m["points"]):
                self._marker_handles.append(self.server.scene.add_icosphere(
                    f"/targets/{k}_{name}", radius=0.025, color=TARGET_COLOUR, position=tuple(p)))
            for k, (name, V) in enumerate(m["polygons"]):
                segs = np.stack([V, np.roll(V, -1, axis=0)], axis=1) + [0, 0, 0.002]
                self._marker_handles.append(self.server.scene.add_line_segments(
                    f"/support/{k}_{name}", points=segs.astype(np.float32), colors=SUPPORT_COLOUR, line_width=4.0))
            for k, ob in enumerate(m["obstacles"]):
                V, F = _primitive(ob.geometry) if ob.kind != "mesh" else _hull_of(ob)
                self._marker_handles.append(self.server.scene.add_mesh_simple(
                    f"/obstacles/{k}", V.astype(np.float32), F.astype(np.uint32), color=OBSTACLE_COLOUR,
                    opacity=0.6, position=tuple(ob.center), wxyz=tuple(_wxyz(ob.rotation))))
            self._com = self.server.scene.add_icosphere("/com", radius=0.015, color=(20, 20, 20))
            self._marker_handles.append(self._com)
            self._show(min(int(self.slider.value), sc.n - 1))

    def _show(self, i):
        with self._lock:
            sc = self.scene
            self.viz.display(sc.Q[i])
            c = sc.com(i)
            self._com.position = (float(c[0]), float(c[1]), 0.004)
            failed = sc.failed_checks(i)
            state = "passes every check" if not failed else "fails " + ", ".join(failed)
            ytext = "" if sc.y is None else f" at y = {np.array2string(sc.y, precision=3)}"
            self.status.content = (f"**{sc.problem.name}**{ytext}: {int(sc.ok.sum())} of {sc.n} samples pass "
                                   f"every check (ghosts: blue pass, red fail). Sample {i}: {state}.")
            self.current = i

    def _set_ghosts_visible(self, visible):
        for h in self._ghost_handles:
            h.visible = bool(visible)

    def _set_opacity(self, opacity):
        self.opacity = float(opacity)
        for h in self._ghost_handles:
            h.opacity = self.opacity

    # -------------------------------------------------------------------------------------- API
    @property
    def ghost_handles(self):
        """The viser handles of the ghosts (one batched mesh per collision geometry, one instance per sample)."""
        return list(self._ghost_handles)

    @property
    def url(self):
        return f"http://{self.host}:{self.port}/"

    def set_sample(self, i):
        """Show sample i (as the slider does)."""
        if not 0 <= int(i) < self.scene.n:
            raise IndexError(f"sample index {i} out of range [0, {self.scene.n})")
        self.slider.value = int(i)
        self._show(int(i))

    def set_y(self, y):
        """A new task parameter: new samples of q(x | y) and the targets at y (conditional models)."""
        with self._lock:
            self.scene.resample(y)
            self._draw_samples()

    def wait(self):
        """Serve until interrupted (Ctrl-C)."""
        try:
            while not self._closed.is_set():
                time.sleep(0.5)
        except KeyboardInterrupt:
            pass
        finally:
            self.close()

    def close(self):
        self._closed.set()
        self.server.stop()


def _hull_of(ob):
    from scipy.spatial import ConvexHull
    V = np.asarray(ob.vertices, float)
    return V, ConvexHull(V).simplices


def show(model, problem=None, *, n=20, seed=0, y=None, host="127.0.0.1", port=8080, block=False, ghosts=True):
    """Serve the viewer of a model (a mixture or a model file path; its problem from the file's metadata or
    given: a problem, its name or a spec path) with n samples; returns the `Viewer` (block=True: serve until
    Ctrl-C)."""
    from pinvi.distributions import load
    if not hasattr(model, "sample"):
        model = load(model)
    scene = Scene(problem_for_model(model, problem), model, n=n, seed=seed, y=y)
    viewer = Viewer(scene, host=host, port=port, ghosts=ghosts)
    if block:
        viewer.wait()
    return viewer


# ------------------------------------------------------------------------------------------ still image
def still(problem, model, path, *, n=8, seed=0, y=None, views=("front", "side"), size=(11, 6), dpi=110,
          ghost_alpha=0.12):
    """A PNG of n samples without a browser (matplotlib): the first sample's collision hulls shaded, the others
    as ghosts (blue pass, red fail), the targets, support polygon and obstacles; one panel per view ('front': from
    +x, 'side': from +y, 'top', 'perspective'). Returns the path."""
    from matplotlib.colors import to_rgb
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

    from pinvi.figures import plt, save
    problem = problem_for_model(model, problem) if not hasattr(problem, "target") else problem
    scene = problem if isinstance(problem, Scene) else Scene(problem, model, n=n, seed=seed, y=y)
    gmodel, meshes = _hull_meshes(scene.robot)
    P, R = scene.placements(gmodel)
    light = np.array([0.4, 0.3, 0.85])
    light /= np.linalg.norm(light)
    angles = {"front": (8, 0), "side": (8, 90), "top": (89, -90), "perspective": (22, 35)}
    for v in views:
        if v not in angles:
            raise ValueError(f"unknown view {v!r}; views: {', '.join(angles)}")
    fig = plt.figure(figsize=size)
    tris_all = []
    for s in range(scene.n):
        tris = [np.einsum("ij,fkj->fki", R[s, g], V[F]) + P[s, g] for g, (V, F) in enumerate(meshes)]
        tris_all.append(np.concatenate(tris) if tris else np.zeros((0, 3, 3)))
    pts = np.concatenate([t.reshape(-1, 3) for t in tris_all] + [p[None] for _, p in scene.markers["points"]])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    half = 0.5 * float(np.max(hi - lo)) + 0.05
    mid = 0.5 * (lo + hi)
    for k, v in enumerate(views):
        ax = fig.add_subplot(1, len(views), k + 1, projection="3d")
        for s in range(scene.n - 1, -1, -1):
            T = tris_all[s]
            base = np.array(to_rgb(np.array(OK_COLOUR if scene.ok[s] else FAIL_COLOUR) / 255))
            if s == 0:
                nrm = np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0])
                nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-12
                shade = 0.45 + 0.55 * np.abs(nrm @ light)
                colours = np.clip(shade[:, None] * base, 0, 1)
                ax.add_collection3d(Poly3DCollection(T, facecolors=colours, edgecolors="none", alpha=0.95))
            else:
                ax.add_collection3d(Poly3DCollection(T, facecolors=base, edgecolors="none", alpha=ghost_alpha))
        for name, p in scene.markers["points"]:
            ax.scatter(*p, color=np.array(TARGET_COLOUR) / 255, s=60, marker="*", depthshade=False)
        for name, V in scene.markers["polygons"]:
            ax.add_collection3d(Line3DCollection(np.stack([V, np.roll(V, -1, axis=0)], axis=1),
                                                 colors=[np.array(SUPPORT_COLOUR) / 255], linewidths=1.5))
        for ob in scene.markers["obstacles"]:
            V, F = _primitive(ob.geometry) if ob.kind != "mesh" else _hull_of(ob)
            W = V @ ob.rotation.T + ob.center
            ax.add_collection3d(Poly3DCollection(W[F], facecolors=np.array(OBSTACLE_COLOUR) / 255, alpha=0.35,
                                                 edgecolors="none"))
        for i, setter in enumerate((ax.set_xlim, ax.set_ylim, ax.set_zlim)):
            setter(mid[i] - half, mid[i] + half)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(*angles[v])
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_zticks([])
        ax.set_title(v, fontsize=9)
    ytext = "" if scene.y is None else f" at y = {np.array2string(scene.y, precision=2)}"
    fig.suptitle(f"{scene.problem.name}{ytext}: {scene.n} samples, {int(scene.ok.sum())} pass every check "
                 f"(blue pass, red fail; the first shaded)", fontsize=10)
    save(fig, path, dpi=dpi)
    return path
