"""Ray casting of a level camera in the world: exact perspective, occlusion and mip-mapped texels.

The camera's optical axis stays horizontal (yaw only, any height), so every pixel column sees one
vertical ray plane: a 2-D cast of one ray per column against the wall segments gives the wall's
z-depth for the whole column, and the floor and ceiling depth depend on the row only. Texture
coordinates are then outer products of per-row and per-column terms, looked up with
`cv2.remap` (bilinear) in two neighbouring mip levels and blended (trilinear filtering).
"""

from __future__ import annotations

import cv2
import numpy as np

from keyplaces.datasets.synthetic.world import World

FAR_M = 1.0e4
LOD_BIAS = 0.0


class Renderer:
    """Renders (H, W) uint8 grey images and z-depth of `world` through a pinhole camera.

    fx, fy, cx, cy: pixels (cameras x right, y down, z forward).
    """

    def __init__(self, world: World, width: int, height: int, fx: float, fy: float, cx: float, cy: float):
        self.world = world
        self.width, self.height = width, height
        self.fx, self.fy = fx, fy
        self.x_over_z = ((np.arange(width) - cx) / fx).astype(np.float64)
        self.y_over_z = ((np.arange(height) - cy) / fy).astype(np.float64)
        self.walls = w = world.walls
        rects = world.atlas.rects.astype(np.float64)
        self.wall_rects = rects[w.surface]
        self.wall_end = w.end
        self.floor_rect = rects[0]
        self.ceiling_rect = rects[1] if world.has_ceiling else None
        self.max_level = world.atlas.levels - 1
        self.y_offset = world.atlas.y_offset.astype(np.float64)
        self.tan_half_fov = float(np.max(np.abs(self.x_over_z)))

    def visible_walls(self, origin: np.ndarray, forward: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Indices (K,) int64 of the faces a camera at `origin` ((2,) x, z) looking along `forward`
        may see: facing it, not wholly behind it or outside one side of its field of view, and nearer
        than the world's view distance. Conservative: every face a ray can hit is kept."""
        w = self.walls
        rel0, rel1 = w.start - origin, self.wall_end - origin
        facing = (rel0 * w.normal).sum(axis=1) < 0  # the camera is on the side the face looks into
        z0, z1 = rel0 @ forward, rel1 @ forward
        x0, x1 = rel0 @ right, rel1 @ right
        slack = self.tan_half_fov * 1.01
        keep = facing & ((z0 > 0) | (z1 > 0))
        keep &= ~((x0 > slack * z0) & (x1 > slack * z1)) & ~((x0 < -slack * z0) & (x1 < -slack * z1))
        if np.isfinite(self.world.view_distance_m):
            u = np.clip(-(rel0 * w.tangent).sum(axis=1), 0.0, w.length)
            nearest = np.linalg.norm(rel0 + u[:, None] * w.tangent, axis=1)
            keep &= nearest < self.world.view_distance_m
        return np.flatnonzero(keep)

    def cast_columns(self, origin: np.ndarray, direction: np.ndarray, candidates: np.ndarray | None = None):
        """Nearest front-facing wall per ray. origin: (2,) x, z; direction: (W, 2), unnormalised,
        with unit component along the optical axis; candidates: (K,) face indices to test (None:
        all). Returns t (W,) (z-depth, inf when no hit), face index (W,) int64 (meaningless where
        t is inf) and the distance along the face from its start (W,) metres."""
        w = self.walls
        idx = np.arange(len(w)) if candidates is None else candidates
        cols = len(direction)
        if idx.size == 0:
            return np.full(cols, np.inf), np.zeros(cols, np.int64), np.zeros(cols)
        rel = w.start[idx] - origin  # (K, 2)
        e = w.tangent[idx]
        dx, dz = direction[:, :1], direction[:, 1:]
        denom = dx * e[:, 1] - dz * e[:, 0]  # cross(d, e): (W, K)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / denom
            t = (rel[:, 0] * e[:, 1] - rel[:, 1] * e[:, 0]) * inv
            along = (rel[:, 0] * dz - rel[:, 1] * dx) * inv
        facing = (dx * w.normal[idx, 0] + dz * w.normal[idx, 1]) < 0
        ok = facing & (t > 1e-6) & (along >= -1e-9) & (along <= w.length[idx] + 1e-9)
        t = np.where(ok, t, np.inf)
        best = np.argmin(t, axis=1)
        rows = np.arange(cols)
        return t[rows, best], idx[best], along[rows, best]

    def _cast_view(self, x: float, z: float, yaw: float, column_stride: int = 1):
        """A level camera at ground position (x, z) looking along (sin yaw, cos yaw): its right axis
        (2,), the ray direction (W', 2) of every column_stride-th column, and `cast_columns`' (t, face,
        along) for those rays."""
        right = np.array([np.cos(yaw), -np.sin(yaw)])
        forward = np.array([np.sin(yaw), np.cos(yaw)])
        origin = np.array([x, z])
        direction = self.x_over_z[::column_stride, None] * right[None] + forward[None]
        return right, direction, self.cast_columns(origin, direction, self.visible_walls(origin, forward, right))

    def _plane_depths(self, y_over_z: np.ndarray, height_m: float):
        """Per image row with ray slope y_over_z (R,): (below (R,) bool: the floor's half, the height
        (R,) of the camera above the floor or below the ceiling, the z-depth (R,) of the floor or
        ceiling, inf where the row meets neither: the horizon, or the sky without a ceiling)."""
        below = y_over_z > 0
        plane_height = np.where(below, height_m, self.world.wall_height_m - height_m)
        with np.errstate(divide="ignore"):
            t_row = np.where(y_over_z != 0, plane_height / np.abs(y_over_z), np.inf)
        has_plane = below | (self.world.has_ceiling & ~below)
        return below, plane_height, np.where(has_plane & np.isfinite(t_row), t_row, np.inf)

    def render(self, x: float, z: float, yaw: float, height_m: float, want_depth: bool = True,
               want_ground_x: bool = False):
        """Image (H, W) uint8 grey levels and z-depth (H, W) float32 metres (0: sky; None unless
        `want_depth`) of a camera at ground position (x, z), `height_m` above the floor, looking along
        (sin yaw, cos yaw). With `want_ground_x`, also the (H, W) float32 world x of each pixel's
        surface point."""
        world, walls = self.world, self.walls
        right, direction, (t_col, seg, along) = self._cast_view(x, z, yaw)
        hit_wall = np.isfinite(t_col)
        t_col_safe = np.where(hit_wall, t_col, FAR_M)

        # Walls: atlas texel coordinates and mip level per column.
        dens = world.wall_texels_per_m
        rect = self.wall_rects[seg]
        tex_u = (walls.tex_offset_m[seg] + along) * dens
        periodic = walls.tex_period_m[seg] > 0
        wall_x0 = rect[:, 0] + np.where(periodic, np.mod(tex_u, rect[:, 2]), np.clip(tex_u, 0.0, rect[:, 2] - 1.0))
        wall_top = walls.height[seg] - height_m  # above the camera
        wall_y_base = rect[:, 1] + wall_top * dens
        wall_y_slope = t_col_safe * dens
        n_vec = walls.normal[seg]
        e_vec = walls.tangent[seg]
        d_dot_n = np.einsum("ij,ij->i", direction, n_vec)
        d_dot_e = np.einsum("ij,ij->i", direction, e_vec)
        with np.errstate(divide="ignore", invalid="ignore"):
            along_per_px = np.abs(t_col_safe / self.fx * (right @ e_vec.T - (right @ n_vec.T) * d_dot_e / d_dot_n))
        footprint = np.maximum(np.nan_to_num(along_per_px, nan=1.0, posinf=1e3), t_col_safe / self.fy) * dens
        wall_level = np.clip(np.log2(np.maximum(footprint, 1e-6)) + LOD_BIAS, 0.0, self.max_level)

        # Floor and ceiling: depth, level and coordinates per row.
        yv = self.y_over_z
        below, plane_height, t_row = self._plane_depths(yv, height_m)
        t_row_safe = np.minimum(t_row, FAR_M)
        pdens = world.plane_texels_per_m
        plane_fp = np.maximum(t_row_safe / self.fx, t_row_safe**2 / (plane_height * self.fy)) * pdens
        plane_level = np.clip(np.log2(np.maximum(plane_fp, 1e-6)) + LOD_BIAS, 0.0, self.max_level)
        x_min, z_min = world.origin
        floor_rect = self.floor_rect
        ceil_rect = self.ceiling_rect if self.ceiling_rect is not None else floor_rect
        row_rect = np.where(below[:, None], floor_rect[None], ceil_rect[None])  # (H, 4)
        plane_x_base = row_rect[:, 0] + (x - x_min) * pdens
        plane_z_base = row_rect[:, 1] + (z - z_min) * pdens

        f32 = np.float32
        shape = (self.height, self.width)
        wall_px = t_col_safe.astype(f32)[None, :] < np.minimum(t_row, 1e30).astype(f32)[:, None]  # (H, W)
        if not world.has_ceiling:  # the sky above each face's top, and where no face is hit
            wall_px &= (self.y_over_z.astype(f32)[:, None] * t_col_safe.astype(f32)[None, :]
                        >= -wall_top.astype(f32)[None, :]) & hit_wall[None, :]
        wall_mask = wall_px.view(np.uint8)  # cv2.copyTo is much faster than numpy's masked copies

        def per_column(values: np.ndarray) -> np.ndarray:
            return cv2.repeat(values.astype(f32)[None, :], self.height, 1)

        base_level_w = np.floor(np.minimum(wall_level, self.max_level - 1e-6))
        base_level_p = np.floor(np.minimum(plane_level, self.max_level - 1e-6))
        frac = np.empty(shape, f32)
        frac[:] = np.clip(plane_level - base_level_p, 0.0, 1.0).astype(f32)[:, None]
        cv2.copyTo(per_column(np.clip(wall_level - base_level_w, 0.0, 1.0)), wall_mask, frac)
        yv32 = yv.astype(f32)[:, None]
        if world.floor_period_m is not None:
            period = np.float32(world.floor_period_m * pdens)
            texels = (t_row_safe * pdens).astype(f32)[:, None]
            wrapped_x = _wrap(np.float32(x * pdens) + texels * direction[:, 0].astype(f32)[None, :], period)
            wrapped_z = _wrap(np.float32(z * pdens) + texels * direction[:, 1].astype(f32)[None, :], period)
        layers = []
        for step in (0, 1):
            lw = np.minimum(base_level_w + step, self.max_level)
            lp = np.minimum(base_level_p + step, self.max_level)
            sw, sp = np.exp2(-lw), np.exp2(-lp)
            off_w, off_p = self.y_offset[lw.astype(np.int64)], self.y_offset[lp.astype(np.int64)]
            # walls: x per column, y = base + slope * yv; planes: x = xb + t_row * dir_x * pdens, z likewise
            wx = ((wall_x0 + 0.5) * sw - 0.5).astype(f32)
            wy_base = ((wall_y_base + 0.5) * sw - 0.5 + off_w).astype(f32)
            wy_slope = (wall_y_slope * sw).astype(f32)
            pt = (t_row_safe * pdens * sp).astype(f32)[:, None]
            if world.floor_period_m is None:
                map_x = pt * direction[:, 0].astype(f32)[None, :]
                map_x += ((plane_x_base + 0.5) * sp - 0.5).astype(f32)[:, None]
                map_y = pt * direction[:, 1].astype(f32)[None, :]
                map_y += ((plane_z_base + 0.5) * sp - 0.5 + off_p).astype(f32)[:, None]
            else:  # the level-0 texels wrapped into one period, scaled to the row's level
                scale = sp.astype(f32)[:, None]
                map_x = wrapped_x + ((row_rect[:, 0] + 0.5).astype(f32))[:, None]
                map_x *= scale
                map_x -= np.float32(0.5)
                map_y = wrapped_z + ((row_rect[:, 1] + 0.5).astype(f32))[:, None]
                map_y *= scale
                map_y += (off_p - 0.5).astype(f32)[:, None]
            cv2.copyTo(per_column(wx), wall_mask, map_x)
            wall_y = wy_slope[None, :] * yv32
            wall_y += wy_base[None, :]
            cv2.copyTo(wall_y, wall_mask, map_y)
            layers.append(cv2.remap(world.atlas.image, map_x, map_y, cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_REPLICATE))
        image = cv2.blendLinear(layers[0], layers[1], 1.0 - frac, frac)
        depth = None
        if want_depth or want_ground_x:
            depth = np.empty(shape, f32)
            depth[:] = np.minimum(t_row, FAR_M).astype(f32)[:, None]
            cv2.copyTo(per_column(t_col_safe), wall_mask, depth)
        if not world.has_ceiling:  # rows at and above the horizon: the sky where no face is
            top = int(np.count_nonzero(~np.isfinite(t_row)))  # y/z grows down the rows: the first `top`
            image[:top] = np.where(wall_px[:top], image[:top], np.uint8(world.sky_level))
            if depth is not None:
                depth[:top] = np.where(wall_px[:top], depth[:top], np.float32(0.0))
        if not want_ground_x:
            return image, depth
        t_pix = np.minimum(depth, FAR_M)
        ground_x = (x + t_pix * direction[None, :, 0]).astype(np.float32)
        return image, depth, ground_x


    def area_in_view(self, x: float, z: float, yaw: float, height_m: float, stride: int = 8) -> np.ndarray:
        """(n_areas,) int64 pixels of each area's surfaces in the view of a camera placed as in
        `render`, counted on every `stride`-th row and column: a wall pixel belongs to its face's
        area, a floor or ceiling pixel to the area of the ground point under it; sky and surfaces
        outside every area are not counted. The area filling most of the view is the place an
        appearance-only method can tell the frame belongs to (the camera sees the next area before
        it enters it)."""
        world = self.world
        _, direction, (t_col, face, _) = self._cast_view(x, z, yaw, stride)
        yv = self.y_over_z[::stride]
        _, _, t_row = self._plane_depths(yv, height_m)
        wall_px = t_col[None, :] < t_row[:, None]
        if not world.has_ceiling:  # above a face's top is sky
            wall_top = self.walls.height[face] - height_m
            wall_px &= yv[:, None] * t_col[None, :] >= -wall_top[None, :]
        wall_area = np.where(np.isfinite(t_col), self.walls.area[face], -1)
        areas = np.broadcast_to(wall_area[None, :], wall_px.shape).copy()
        plane_px = ~wall_px & np.isfinite(t_row)[:, None]
        rows, cols = np.nonzero(plane_px)
        ground = np.array([x, z])[None, :] + t_row[rows, None] * direction[cols]
        areas[rows, cols] = world.area_at(ground[:, 0], ground[:, 1])
        areas[~wall_px & ~plane_px] = -1
        counted = areas[areas >= 0]
        return np.bincount(counted, minlength=world.n_areas).astype(np.int64)

def _wrap(values: np.ndarray, period: np.float32) -> np.ndarray:
    """values modulo period, in [0, period) (numpy's float mod is several times slower)."""
    out = values - np.floor(values * (np.float32(1.0) / period)) * period
    return np.clip(out, np.float32(0.0), np.nextafter(period, np.float32(0.0)), out=out)
