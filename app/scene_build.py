"""The 3D scene of a result, built on any pyvista plotter (no Qt here).

The interactive view (`views/scene_view.py`, a pyvistaqt QtInteractor) and the
headless PNG export (`pyvista.Plotter(off_screen=True)`, which needs no
display) draw the very same scene through `SceneBuilder`, so a screenshot
made by a test or a script is what the user sees.

Camera frusta are coloured by role (normal, in a collinear triplet, the
selection); virtual cameras are violet octahedra at their reconstructed
centres; a polyline joins the cameras in image order (the path of a
sequence). Far points (a forward-moving camera triangulates many near the
focus of expansion at huge depths) can be hidden so they do not shrink the
interesting part of the scene to a dot.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core import explain

from . import style


def _rgb(hex_color: str) -> np.ndarray:
    h = hex_color.lstrip("#")
    return np.array([int(h[k:k + 2], 16) for k in (0, 2, 4)], np.uint8)


@dataclass
class SceneData:
    """One model of a result, in the form the scene draws."""

    model_index: int
    names: list[str]
    ids: np.ndarray  # registered image ids, ascending
    C: np.ndarray  # (n, 3) centres (NaN unregistered)
    R: np.ndarray | None  # (n, 3, 3) camera from world
    K: np.ndarray | None
    sizes: np.ndarray
    roles: list[str]
    points: np.ndarray  # (N, 3)
    colors: np.ndarray  # (N, 3) uint8
    virtual_nodes: np.ndarray  # (V,)
    virtual_C: np.ndarray  # (V, 3)
    virtual_triplet: dict = field(default_factory=dict)  # node -> cover triplet index
    triplets: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), int))

    @property
    def baseline(self) -> float:
        """Median distance between consecutive registered cameras (the natural unit of the scene)."""
        c = self.C[self.ids]
        if len(c) < 2:
            return 1.0
        d = np.linalg.norm(np.diff(c, axis=0), axis=1)
        d = d[np.isfinite(d) & (d > 0)]
        return float(np.median(d)) if len(d) else 1.0

    def radius(self) -> float:
        """Robust radius of the scene (cameras and near points) around the cameras' median."""
        if "_radius" in self.__dict__:
            return self._radius
        self._radius = self._compute_radius()
        return self._radius

    def _compute_radius(self) -> float:
        c = self.C[self.ids]
        if len(c) == 0:
            return 1.0
        centre = np.median(c, axis=0)
        r = float(np.linalg.norm(c - centre, axis=1).max())
        keep = self.near_points()
        if keep.any():
            r = max(r, float(np.percentile(np.linalg.norm(self.points[keep] - centre, axis=1), 90)))
        return max(r, self.baseline)

    def near_points(self, factor: float = 1.1) -> np.ndarray:
        """Mask of the points within `factor` x the 97th percentile of their distance to the cameras."""
        key = f"_near_{factor}"
        if key not in self.__dict__:
            self.__dict__[key] = self._near_points(factor)
        return self.__dict__[key]

    def _near_points(self, factor: float) -> np.ndarray:
        if len(self.points) == 0:
            return np.zeros(0, bool)
        c = self.C[self.ids]
        centre = np.median(c, axis=0)
        d = np.linalg.norm(self.points - centre, axis=1)
        ok = np.isfinite(d)
        if not ok.any():
            return ok
        spread = np.linalg.norm(c - centre, axis=1).max() if len(c) else 0.0
        # the farthest few percent are the long tail of points near the focus of expansion
        radius = max(factor * np.percentile(d[ok], 97), 2.0 * spread, 3.0 * self.baseline)
        return ok & (d <= radius)


def scene_data(result, model_index: int = 0) -> SceneData:
    m = result.models[model_index]
    roles = explain.camera_roles(result)
    C = explain.centres(m)
    ids = np.flatnonzero(m.registered & np.all(np.isfinite(C), axis=1))
    colors = m.colors if m.colors is not None else np.full((len(m.points), 3), 170, np.uint8)
    nodes, VC = explain.virtual_centres(m)
    vt = {}
    v = result.averaged.virtual
    if v is not None:
        vt = {int(v.nodes[i]): int(v.anchor[i]) for i in range(v.n)}
    return SceneData(model_index, list(m.names), ids, C, m.R, m.K, m.sizes, roles, np.asarray(m.points, float),
                     np.asarray(colors, np.uint8), nodes, VC, vt, result.cover.triplets)


def frustum_lines(d: SceneData, ids: np.ndarray, size: float):
    """Line segments (apex to corners, and the image rectangle) of the cameras `ids`: (points, lines)."""
    pts, lines = [], []
    for i in ids:
        C = d.C[i]
        if d.R is not None and d.K is not None and np.all(np.isfinite(d.R[i])):
            w, h = d.sizes[i]
            Kinv = np.linalg.inv(d.K[i])
            corners = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], float) @ Kinv.T
            corners = C + size * corners @ d.R[i]  # R^T applied to rows
        else:  # no orientation: a small square facing +z
            corners = C + size * np.array([[-.6, -.4, 1], [.6, -.4, 1], [.6, .4, 1], [-.6, .4, 1]])
        base = 5 * len(pts)  # each camera adds its apex and 4 corners
        pts.append(np.vstack([C, corners]))
        for a, b in ((0, 1), (0, 2), (0, 3), (0, 4), (1, 2), (2, 3), (3, 4), (4, 1)):
            lines.append((2, base + a, base + b))
    if not pts:
        return np.zeros((0, 3)), np.zeros(0, int)
    return np.vstack(pts), np.array(lines, int).ravel()


@dataclass
class SceneOptions:
    point_size: float = 4.0
    camera_scale: float = 1.0  # times the default frustum depth (0.5 baseline)
    show_points: bool = True
    show_cameras: bool = True
    show_path: bool = True
    show_virtual: bool = True
    hide_far_points: bool = True


def frame(must: np.ndarray, bulk: np.ndarray, view: np.ndarray, up: np.ndarray, view_angle_deg: float,
          aspect: float, margin: float = 0.06, bulk_quantile: float = 0.03) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A perspective camera (position, focal point, view up) looking along `view` that shows every point of `must`
    and the bulk of `bulk` (all but `bulk_quantile` at each edge of the picture), with `margin` of the picture free.

    The focal point centres their extent across the view; the distance is the
    least at which each point lies inside the frustum, solved point by point:
    |x| <= (D + z) tan(half angle) for a point x across and z along the view.
    """
    view = view / np.linalg.norm(view)
    up = up - view * (up @ view)
    up = up / np.linalg.norm(up)
    right = np.cross(view, up)
    origin = must.mean(axis=0)
    axes = np.stack([right, up, view])
    m = (must - origin) @ axes.T
    b = (bulk - origin) @ axes.T
    if len(b):  # the bulk: inside the quantiles on both axes across the view
        lo, hi = np.quantile(b[:, :2], bulk_quantile, axis=0), np.quantile(b[:, :2], 1 - bulk_quantile, axis=0)
        b = b[np.all((b[:, :2] >= lo) & (b[:, :2] <= hi), axis=1)]
    q = np.vstack([m, b])
    mid = 0.5 * (q[:, :2].min(axis=0) + q[:, :2].max(axis=0))
    q[:, :2] -= mid
    ty = np.tan(np.radians(view_angle_deg) / 2) * (1 - margin)
    tx = ty * aspect
    extent = max(float(np.abs(q).max()), 1e-9)
    dist = max(float(np.max(np.abs(q[:, 0]) / tx - q[:, 2])), float(np.max(np.abs(q[:, 1]) / ty - q[:, 2])),
               float(np.max(-q[:, 2])) + 0.05 * extent, 1e-9)
    focal = origin + mid[0] * right + mid[1] * up
    return focal - dist * view, focal, up


class SceneBuilder:
    """Draws a SceneData on a pyvista plotter and updates the highlight on selection."""

    def __init__(self, plotter):
        self.plotter = plotter
        self.data: SceneData | None = None
        self.options = SceneOptions()
        self.actors: dict = {}
        self.selected: int | None = None
        self.related: set[int] = set()
        self.selected_triplet: int | None = None

    # ------------------------------------------------------------------
    @property
    def frustum_depth(self) -> float:
        """Default frustum depth: most of a baseline, but never lost in a large scene."""
        d = self.data
        if d is None:
            return self.options.camera_scale
        return max(0.6 * d.baseline, 0.02 * d.radius()) * self.options.camera_scale

    def clear(self) -> None:
        for name in list(self.actors):
            self.plotter.remove_actor(self.actors.pop(name), render=False)
        self.data = None

    def build(self, data: SceneData, options: SceneOptions | None = None, reset_view: bool = True) -> None:
        import pyvista as pv

        if options is not None:
            self.options = options
        self.clear()
        self.data = d = data
        o = self.options
        p = self.plotter
        p.set_background(style.BACKGROUND)
        if o.show_points and len(d.points):
            keep = d.near_points() if o.hide_far_points else np.all(np.isfinite(d.points), axis=1)
            if keep.any():
                cloud = pv.PolyData(d.points[keep])
                cloud["rgb"] = d.colors[keep]
                self.actors["points"] = p.add_mesh(cloud, scalars="rgb", rgb=True, point_size=o.point_size,
                                                   render_points_as_spheres=True, style="points",
                                                   name="points", pickable=False, reset_camera=False, render=False)
        if o.show_path and len(d.ids) >= 2:
            path = pv.lines_from_points(d.C[d.ids])
            self.actors["path"] = p.add_mesh(path, color=style.ROLE["path"], line_width=2, opacity=0.65,
                                             name="path", pickable=False, reset_camera=False, render=False)
        if o.show_cameras and len(d.ids):
            pts, lines = frustum_lines(d, d.ids, self.frustum_depth)
            mesh = pv.PolyData(pts, lines=lines)
            cols = np.repeat(np.array([_rgb(style.ROLE.get(d.roles[i], style.ROLE["normal"])) for i in d.ids]), 8, axis=0)
            mesh.cell_data["rgb"] = cols
            self.actors["cameras"] = p.add_mesh(mesh, scalars="rgb", rgb=True, line_width=2, name="cameras",
                                                pickable=False, reset_camera=False, render=False)
        if o.show_virtual and len(d.virtual_nodes):
            cloud = pv.PolyData(d.virtual_C)
            size = max(0.45 * self.frustum_depth, 0.015 * d.radius())
            glyphs = cloud.glyph(geom=pv.Octahedron(radius=size), scale=False, orient=False)
            self.actors["virtual"] = p.add_mesh(glyphs, color=style.ROLE["virtual"], smooth_shading=False,
                                                name="virtual", pickable=False, reset_camera=False, opacity=0.95,
                                                render=False)
        self._highlight()
        if reset_view:
            self.reset_view()

    def set_selection(self, camera: int | None, related: set[int] | None = None, triplet: int | None = None) -> None:
        self.selected = camera
        self.related = set(related or ())
        self.selected_triplet = triplet
        if self.data is not None:
            self._highlight()

    def _highlight(self):
        import pyvista as pv

        p = self.plotter
        for name in ("sel", "rel", "vsel", "vties"):
            if name in self.actors:
                p.remove_actor(self.actors.pop(name), render=False)
        d = self.data
        if d is None:
            return
        reg = set(map(int, d.ids))
        if self.selected is not None and self.selected in reg:
            pts, lines = frustum_lines(d, np.array([self.selected]), self.frustum_depth * 1.35)
            self.actors["sel"] = p.add_mesh(pv.PolyData(pts, lines=lines), color=style.ROLE["selected"], line_width=5,
                                            name="sel", pickable=False, reset_camera=False, render=False)
        rel = sorted(self.related & reg)
        if rel:
            pts, lines = frustum_lines(d, np.array(rel), self.frustum_depth * 1.2)
            self.actors["rel"] = p.add_mesh(pv.PolyData(pts, lines=lines), color=style.ROLE["related"], line_width=4,
                                            name="rel", pickable=False, reset_camera=False, render=False)
        if self.selected_triplet is not None:
            nodes = [nd for nd, k in d.virtual_triplet.items() if k == self.selected_triplet]
            hit = [np.flatnonzero(d.virtual_nodes == nd) for nd in nodes]
            hit = [h[0] for h in hit if len(h)]
            if hit:
                X = d.virtual_C[hit[0]]
                self.actors["vsel"] = p.add_mesh(pv.Octahedron(radius=0.6 * self.frustum_depth, center=X),
                                                 color=style.ROLE["selected"], name="vsel", pickable=False,
                                                 reset_camera=False, render=False)
                cams = [c for c in d.triplets[self.selected_triplet] if c in reg]
                if cams:
                    seg = np.vstack([np.vstack([X, d.C[c]]) for c in cams])
                    lines = np.array([(2, 2 * q, 2 * q + 1) for q in range(len(cams))]).ravel()
                    self.actors["vties"] = p.add_mesh(pv.PolyData(seg, lines=lines), color=style.ROLE["virtual"],
                                                      line_width=2, name="vties", pickable=False, reset_camera=False, render=False)
        p.render()

    # ------------------------------------------------------------------
    def reset_view(self) -> None:
        """Frame the cameras and the near points from above: across the path in a wide view, along it in a tall one."""
        d = self.data
        p = self.plotter
        if d is None or len(d.ids) == 0:
            p.reset_camera()
            return
        c = d.C[d.ids]
        centre = c.mean(axis=0)
        if d.R is not None and np.all(np.isfinite(d.R[d.ids])):
            R = d.R[d.ids]
            up = -R[:, 1, :].mean(axis=0)
            fwd = R[:, 2, :].mean(axis=0)
        else:
            up, fwd = np.array([0.0, -1.0, 0.0]), np.array([0.0, 0.0, 1.0])
        up /= max(np.linalg.norm(up), 1e-12)
        fwd -= up * (fwd @ up)
        fwd /= max(np.linalg.norm(fwd), 1e-12)
        side = np.cross(fwd, up)
        bulk = d.points[d.near_points()] if len(d.points) else np.zeros((0, 3))
        if len(bulk):
            centre = 0.5 * centre + 0.5 * np.median(bulk, axis=0)
        ext = d.radius()
        w, h = p.window_size
        if w > 1.2 * h:  # a wide view: from the side and above, the path runs across the picture
            eye = centre - 0.35 * ext * fwd + 0.9 * ext * up + 1.0 * ext * side
        else:  # a tall view: from behind and above, the path runs up the picture
            eye = centre - 0.9 * ext * fwd + 1.1 * ext * up + 0.25 * ext * side
        # every camera (and virtual camera shown) and the bulk of the near points, not every stray point
        must = c if not (self.options.show_virtual and len(d.virtual_C)) else np.vstack([c, d.virtual_C])
        cam = p.camera
        position, focal, view_up = frame(must, bulk, centre - eye, up, cam.GetViewAngle(), w / max(h, 1))
        cam.SetFocalPoint(*focal)
        cam.SetPosition(*position)
        cam.SetViewUp(*view_up)
        p.renderer.ResetCameraClippingRange()
        p.render()

    # ------------------------------------------------------------------
    def display_positions(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Display (pixel, origin top-left) positions of camera centres and virtual centres: (ids, xy, vnodes, vxy)."""
        d = self.data
        if d is None:
            return np.zeros(0, int), np.zeros((0, 2)), np.zeros(0, int), np.zeros((0, 2))
        cam = self.plotter.renderer.GetActiveCamera()
        aspect = width / max(height, 1)
        M = cam.GetCompositeProjectionTransformMatrix(aspect, -1, 1)
        A = np.array([[M.GetElement(r, c) for c in range(4)] for r in range(4)])

        def project(X):
            if len(X) == 0:
                return np.zeros((0, 2))
            h = np.c_[X, np.ones(len(X))] @ A.T
            ndc = h[:, :2] / h[:, 3:4]
            behind = h[:, 3] <= 0
            xy = np.stack([(ndc[:, 0] + 1) * 0.5 * width, (1 - ndc[:, 1]) * 0.5 * height], 1)
            xy[behind] = np.nan
            return xy

        vis = self.options.show_virtual
        return (d.ids, project(d.C[d.ids]), d.virtual_nodes if vis else np.zeros(0, int),
                project(d.virtual_C) if vis else np.zeros((0, 2)))

    def pick(self, x: float, y: float, width: int, height: int, radius_px: float = 14.0):
        """('camera', id) or ('virtual', node) nearest to display point (x, y), or None."""
        ids, xy, vn, vxy = self.display_positions(width, height)
        best, kind, key = radius_px, None, None
        for kk, keys, pts in (("camera", ids, xy), ("virtual", vn, vxy)):
            if len(pts) == 0:
                continue
            dist = np.linalg.norm(pts - [x, y], axis=1)
            dist[~np.isfinite(dist)] = np.inf
            j = int(np.argmin(dist))
            if dist[j] < best:
                best, kind, key = dist[j], kk, int(keys[j])
        return None if kind is None else (kind, key)


def render_png(result, path, model_index: int = 0, size=(1400, 900), options: SceneOptions | None = None,
               camera: int | None = None, camera_position=None) -> str:
    """The 3D scene of a result as a PNG, off screen (no display needed); framed by Reset view, or seen from
    `camera_position` (a pyvista camera position, e.g. the 3D view's)."""
    import pyvista as pv

    p = pv.Plotter(off_screen=True, window_size=list(size))
    try:
        b = SceneBuilder(p)
        b.build(scene_data(result, model_index), options)
        if camera is not None:
            b.set_selection(camera)
        if camera_position is not None:
            p.camera_position = camera_position
            p.renderer.ResetCameraClippingRange()
        p.screenshot(str(path))
    finally:
        p.close()
    return str(path)
