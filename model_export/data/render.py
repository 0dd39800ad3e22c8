"""A ray caster for scenes of boxes, vertical cylinders and spheres, with exact depth.

Shading is view-independent (texture x tint x (ambient + diffuse from a fixed light)), so every
view of a surface point sees the same colour: the scenes are photo-consistent by construction.
Camera conventions are the project's: OpenCV axes, pixel centres at integer coordinates,
world-to-camera extrinsics. Depth is z-depth in the camera frame, 0 where no surface is hit.
"""

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

_EPS = 1e-6


@dataclass
class Scene:
    """All primitives of a scene, in world coordinates (metres). R = number of that primitive.

    Boxes: ``box_center`` [R, 3], ``box_half`` [R, 3], ``box_rotation`` [R, 3, 3] (local ->
    world), ``box_inward`` [R] bool (a room seen from inside: normals point inwards),
    ``box_texture`` [R, 6] texture per face (-x, +x, -y, +y, -z, +z).
    Cylinders (axis = local z): ``cyl_center``, ``cyl_radius`` [R], ``cyl_half_height`` [R],
    ``cyl_rotation``, ``cyl_texture`` [R, 3] (side, bottom, top).
    Spheres: ``sphere_center``, ``sphere_radius`` [R], ``sphere_texture`` [R].
    Per primitive: ``*_tint`` [R, 3], ``*_uv_scale`` [R] (metres per texture repeat).
    ``textures`` [T, 3, S, S]; ``light`` [3] unit vector towards the light; ``ambient`` in [0, 1].
    """

    box_center: torch.Tensor
    box_half: torch.Tensor
    box_rotation: torch.Tensor
    box_inward: torch.Tensor
    box_texture: torch.Tensor
    box_tint: torch.Tensor
    box_uv_scale: torch.Tensor
    cyl_center: torch.Tensor
    cyl_radius: torch.Tensor
    cyl_half_height: torch.Tensor
    cyl_rotation: torch.Tensor
    cyl_texture: torch.Tensor
    cyl_tint: torch.Tensor
    cyl_uv_scale: torch.Tensor
    sphere_center: torch.Tensor
    sphere_radius: torch.Tensor
    sphere_texture: torch.Tensor
    sphere_tint: torch.Tensor
    sphere_uv_scale: torch.Tensor
    textures: torch.Tensor
    light: torch.Tensor
    ambient: float
    _atlases: list[torch.Tensor] | None = field(default=None, repr=False)

    def to(self, device: torch.device | str) -> "Scene":
        moved = {
            k: (v.to(device) if torch.is_tensor(v) else v)
            for k, v in self.__dict__.items()
            if k != "_atlases"
        }
        return Scene(**moved)

    def mip_atlases(self) -> list[torch.Tensor]:
        """Atlases [3, S/2^l, T*S/2^l] of the textures side by side, full size down to 1 texel."""
        if self._atlases is None:
            levels = [self.textures]
            while levels[-1].shape[-1] > 1:
                levels.append(F.avg_pool2d(levels[-1], 2))
            self._atlases = [torch.cat(list(level), dim=-1) for level in levels]
        return self._atlases


@dataclass
class Hits:
    """Nearest hits of R rays: ``t`` [R] (inf: none), ``normal`` [R, 3], ``uv`` [R, 2] (in
    texture repeats), ``texture`` [R] long, ``tint`` [R, 3], ``uv_scale`` [R] (m per repeat)."""

    t: torch.Tensor
    normal: torch.Tensor
    uv: torch.Tensor
    texture: torch.Tensor
    tint: torch.Tensor
    uv_scale: torch.Tensor

    def keep_nearer(self, other: "Hits") -> "Hits":
        nearer = other.t < self.t
        pick = lambda a, b: torch.where(nearer.reshape(-1, *([1] * (a.dim() - 1))), b, a)  # noqa: E731
        return Hits(
            *(
                pick(a, b)
                for a, b in zip(self.__dict__.values(), other.__dict__.values(), strict=True)
            )
        )


def _local(
    origins: torch.Tensor, directions: torch.Tensor, center: torch.Tensor, rotation: torch.Tensor
):
    """Rays [R, 3] in each primitive's frame: [R, P, 3] origins and directions."""
    o = torch.einsum("rj,pjk->rpk", origins, rotation) - torch.einsum(
        "pj,pjk->pk", center, rotation
    )
    d = torch.einsum("rj,pjk->rpk", directions, rotation)
    return o, d


def _nearest_of(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Min over the primitive axis of [R, P]: (t [R], index [R])."""
    if t.shape[1] == 0:
        return torch.full(t.shape[:1], float("inf"), device=t.device), torch.zeros(
            t.shape[:1], dtype=torch.long, device=t.device
        )
    return t.min(dim=1)


def _gather(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """x [R, P, ...] at index [R] -> [R, ...]."""
    shape = (x.shape[0], 1, *x.shape[2:])
    return x.gather(1, index.reshape(-1, 1, *([1] * (x.dim() - 2))).expand(shape)).squeeze(1)


def _boxes(scene: Scene, origins: torch.Tensor, directions: torch.Tensor) -> Hits:
    o, d = _local(origins, directions, scene.box_center, scene.box_rotation)  # [R, P, 3]
    safe_d = torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
    half = scene.box_half.unsqueeze(0)
    t1, t2 = (-half - o) / safe_d, (half - o) / safe_d
    t_near = torch.minimum(t1, t2).amax(-1)
    t_far = torch.maximum(t1, t2).amin(-1)
    t = torch.where(t_near > _EPS, t_near, t_far)
    t = torch.where((t_far >= t_near) & (t > _EPS), t, torch.full_like(t, float("inf")))
    t, index = _nearest_of(t)
    point = _gather(o, index) + t.unsqueeze(-1) * _gather(d, index)  # local [R, 3]
    half_hit = scene.box_half[index]
    ratio = point / half_hit
    axis = ratio.abs().argmax(-1)  # [R]
    sign = torch.gather(ratio, 1, axis[:, None]).squeeze(1).sign()
    normal_local = F.one_hot(axis, 3).float() * sign[:, None]
    inward = scene.box_inward[index]
    normal_local = torch.where(inward[:, None], -normal_local, normal_local)
    normal = torch.einsum("rjk,rk->rj", scene.box_rotation[index], normal_local)
    others = torch.tensor([[1, 2], [0, 2], [0, 1]], device=axis.device)[axis]  # [R, 2]
    uv = torch.gather(point, 1, others) / scene.box_uv_scale[index, None]
    face = axis * 2 + (sign > 0).long()
    texture = torch.gather(scene.box_texture[index], 1, face[:, None]).squeeze(1)
    return Hits(t, normal, uv, texture, scene.box_tint[index], scene.box_uv_scale[index])


def _solve_entry(a: torch.Tensor, b: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Smallest root > eps of a t^2 + b t + c = 0 (inf where none)."""
    disc = b * b - 4 * a * c
    root = disc.clamp_min(0).sqrt()
    safe_a = torch.where(a.abs() < 1e-12, torch.full_like(a, 1e-12), a)
    t_in, t_out = (-b - root) / (2 * safe_a), (-b + root) / (2 * safe_a)
    t = torch.where(t_in > _EPS, t_in, t_out)
    return torch.where((disc >= 0) & (t > _EPS), t, torch.full_like(t, float("inf")))


def _cylinders(scene: Scene, origins: torch.Tensor, directions: torch.Tensor) -> Hits:
    o, d = _local(origins, directions, scene.cyl_center, scene.cyl_rotation)
    radius, half_h = scene.cyl_radius.unsqueeze(0), scene.cyl_half_height.unsqueeze(0)
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = 2 * (o[..., 0] * d[..., 0] + o[..., 1] * d[..., 1])
    c = o[..., 0] ** 2 + o[..., 1] ** 2 - radius**2
    t_side = _solve_entry(a, b, c)
    z_side = o[..., 2] + t_side * d[..., 2]
    t_side = torch.where(z_side.abs() <= half_h, t_side, torch.full_like(t_side, float("inf")))
    safe_dz = torch.where(d[..., 2].abs() < 1e-12, torch.full_like(d[..., 2], 1e-12), d[..., 2])
    caps = []
    for sign in (-1.0, 1.0):
        t_cap = (sign * half_h - o[..., 2]) / safe_dz
        x, y = o[..., 0] + t_cap * d[..., 0], o[..., 1] + t_cap * d[..., 1]
        ok = (t_cap > _EPS) & (x * x + y * y <= radius**2)
        caps.append(torch.where(ok, t_cap, torch.full_like(t_cap, float("inf"))))
    surfaces = torch.stack([t_side, caps[0], caps[1]], dim=-1)  # [R, P, 3]
    t_per, which_per = surfaces.min(-1)
    t, index = _nearest_of(t_per)
    which = which_per.gather(1, index[:, None]).squeeze(1)
    point = _gather(o, index) + t.unsqueeze(-1) * _gather(d, index)
    r = scene.cyl_radius[index]
    side = which == 0
    normal_local = torch.where(
        side[:, None],
        torch.stack([point[:, 0] / r, point[:, 1] / r, torch.zeros_like(r)], -1),
        torch.stack(
            [torch.zeros_like(r), torch.zeros_like(r), torch.where(which == 2, 1.0, -1.0)], -1
        ),
    )
    normal = torch.einsum("rjk,rk->rj", scene.cyl_rotation[index], normal_local)
    side_uv = torch.stack([torch.atan2(point[:, 1], point[:, 0]) * r, point[:, 2]], -1)
    uv = torch.where(side[:, None], side_uv, point[:, :2]) / scene.cyl_uv_scale[index, None]
    texture = torch.gather(scene.cyl_texture[index], 1, which[:, None]).squeeze(1)
    return Hits(t, normal, uv, texture, scene.cyl_tint[index], scene.cyl_uv_scale[index])


def _spheres(scene: Scene, origins: torch.Tensor, directions: torch.Tensor) -> Hits:
    o = origins.unsqueeze(1) - scene.sphere_center.unsqueeze(0)  # [R, P, 3]
    d = directions.unsqueeze(1).expand_as(o)
    radius = scene.sphere_radius.unsqueeze(0)
    t = _solve_entry((d * d).sum(-1), 2 * (o * d).sum(-1), (o * o).sum(-1) - radius**2)
    t, index = _nearest_of(t)
    point = _gather(o, index) + t.unsqueeze(-1) * _gather(d, index)
    r = scene.sphere_radius[index]
    normal = point / r[:, None]
    latitude = torch.asin(normal[:, 2].clamp(-1, 1))
    uv = torch.stack([torch.atan2(point[:, 1], point[:, 0]) * r, latitude * r], -1)
    uv = uv / scene.sphere_uv_scale[index, None]
    return Hits(
        t,
        normal,
        uv,
        scene.sphere_texture[index],
        scene.sphere_tint[index],
        scene.sphere_uv_scale[index],
    )


def cast_rays(scene: Scene, origins: torch.Tensor, directions: torch.Tensor) -> Hits:
    """Nearest hits of rays ``origins + t * directions`` ([R, 3] each, directions any length)."""
    hits = _boxes(scene, origins, directions)
    if scene.cyl_radius.numel():
        hits = hits.keep_nearer(_cylinders(scene, origins, directions))
    if scene.sphere_radius.numel():
        hits = hits.keep_nearer(_spheres(scene, origins, directions))
    return hits


def shade(scene: Scene, hits: Hits, pixel_footprint: torch.Tensor) -> torch.Tensor:
    """View-independent colour [R, 3] in [0, 1] of each hit (black where nothing is hit).

    Textures are filtered trilinearly (mip-mapped) by ``pixel_footprint`` [R], the width in
    metres that one pixel covers at the hit, so distant and oblique surfaces do not alias.
    """
    count, size = scene.textures.shape[0], scene.textures.shape[-1]
    atlases = scene.mip_atlases()
    mirrored = 1 - ((hits.uv % 2) - 1).abs()  # mirror-repeat keeps tiles seamless
    hit = torch.isfinite(hits.t)
    texels = pixel_footprint / hits.uv_scale * size
    level = torch.log2(texels.clamp_min(1.0)).clamp(max=len(atlases) - 1)
    level = torch.where(hit, level, torch.zeros_like(level))
    albedo = torch.zeros(hits.t.shape[0], 3, device=hits.t.device)
    base = level.floor().long()
    for index, atlas in enumerate(atlases):
        for lower, weight in ((True, 1 - (level - base)), (False, level - base)):
            chosen = (base == index) if lower else (base + 1 == index)
            if not chosen.any():
                continue
            texel = 0.5 / atlas.shape[-2]
            u = (hits.texture[chosen].float() + mirrored[chosen, 0].clamp(texel, 1 - texel)) / count
            grid = torch.stack([2 * u - 1, 2 * mirrored[chosen, 1] - 1], -1).reshape(1, 1, -1, 2)
            colour = F.grid_sample(atlas[None], grid, mode="bilinear", align_corners=False)[
                0, :, 0
            ].T
            albedo[chosen] += weight[chosen, None] * colour
    diffuse = (hits.normal * scene.light).sum(-1).clamp_min(0)
    colour = albedo * hits.tint * (scene.ambient + (1 - scene.ambient) * diffuse)[:, None]
    return torch.where(hit[:, None], colour, torch.zeros_like(colour)).clamp(0, 1)


def render_view(
    scene: Scene, intrinsics: torch.Tensor, world_to_camera: torch.Tensor, size: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Render one view: image [3, H, W] in [0, 1] and z-depth [H, W] (metres, 0 = no hit).

    Args:
        intrinsics: [3, 3] at (H, W); world_to_camera: [4, 4]; size: (H, W).
    """
    height, width = size
    device = scene.textures.device
    ys, xs = torch.meshgrid(
        torch.arange(height, dtype=torch.float32, device=device),
        torch.arange(width, dtype=torch.float32, device=device),
        indexing="ij",
    )
    pixels = torch.stack(
        [xs.reshape(-1), ys.reshape(-1), torch.ones(height * width, device=device)], -1
    )
    camera_dirs = pixels @ torch.linalg.inv(intrinsics).T  # z = 1: t along it is the z-depth
    rotation, translation = world_to_camera[:3, :3], world_to_camera[:3, 3]
    directions = camera_dirs @ rotation  # R^T d for each row
    origin = -(rotation.T @ translation)
    hits = cast_rays(scene, origin.expand_as(directions), directions)
    length = directions.norm(dim=-1)
    obliquity = ((hits.normal * directions).sum(-1).abs() / length).clamp_min(0.2)
    footprint = hits.t * length / intrinsics[0, 0] / obliquity
    image = shade(scene, hits, footprint).T.reshape(3, height, width)
    depth = torch.where(torch.isfinite(hits.t), hits.t, torch.zeros_like(hits.t)).reshape(
        height, width
    )
    return image, depth
