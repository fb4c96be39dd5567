"""Fluoroscopy-like frames of an episode, to PNG or GIF (for people, and later for tip tracking).

Each frame is the patient's DSA-like contrast image (``vessel_builder.render.angiogram``,
computed once per patient and view) with the devices drawn as radiopaque wires (transmission
``exp(-MU_DEVICE * chord)`` through a wire of the device's radius, as ``angiogram`` draws
devices) and the target as an orange ring of the target's vessel diameter. Same projection as
the observation (``render.project``), so pixel positions match what the agent sees.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from endonav.vessel_builder.render import MU_DEVICE, angiogram, project

TARGET_RGB = (255, 127, 14)


class FluoroRenderer:
    """Frames of one patient tree in one view."""

    def __init__(self, tree, view="AP", size_px: int = 600) -> None:
        self.tree, self.view = tree, view
        self.background, self.extent = angiogram(tree, view, size_px)
        h, w = self.background.shape
        u0, u1, v0, v1 = self.extent
        self.px = (u1 - u0) / w
        self.shape = (h, w)

    def _pixel(self, points):
        u, v = project(np.asarray(points, dtype=float), self.tree.frame, self.view)
        col = (u - self.extent[0]) / self.px
        row = (self.extent[3] - v) / self.px
        return col, row

    def frame(self, devices=(), radii=(), target=None, target_radius: float = 0.0
              ) -> np.ndarray:
        """RGB uint8 image: contrast, dark devices (polylines (n, 3) mm), target ring."""
        h, w = self.shape
        dense = np.zeros((h, w))
        rows, cols = np.mgrid[0:h, 0:w]
        for k, pts in enumerate(devices):
            r = max(float(radii[k]) if k < len(radii) else 0.45, 0.6 * self.px) / self.px
            col, row = self._pixel(pts)
            for i in range(len(col) - 1):
                a, b = np.array([col[i], row[i]]), np.array([col[i + 1], row[i + 1]])
                lo = np.floor(np.minimum(a, b) - r - 1).astype(int)
                hi = np.ceil(np.maximum(a, b) + r + 1).astype(int)
                c0, c1 = max(lo[0], 0), min(hi[0] + 1, w)
                r0, r1 = max(lo[1], 0), min(hi[1] + 1, h)
                if c0 >= c1 or r0 >= r1:
                    continue
                qx = cols[r0:r1, c0:c1] - a[0]
                qy = rows[r0:r1, c0:c1] - a[1]
                d = b - a
                dd = float(d @ d)
                t = np.clip((qx * d[0] + qy * d[1]) / dd, 0, 1) if dd > 0 else 0.0 * qx
                dist2 = (qx - t * d[0]) ** 2 + (qy - t * d[1]) ** 2
                chord = 2.0 * np.sqrt(np.maximum(r * r - dist2, 0.0)) * self.px  # mm
                np.maximum(dense[r0:r1, c0:c1], chord, out=dense[r0:r1, c0:c1])
        grey = np.clip(self.background * np.exp(-MU_DEVICE * dense), 0, 1)
        rgb = np.repeat((grey * 255).astype(np.uint8)[..., None], 3, axis=2)
        if target is not None:
            col, row = self._pixel(np.asarray(target)[None])
            rr = max(2.0 * target_radius / self.px, 3.0)
            ring = np.abs(np.hypot(cols - col[0], rows - row[0]) - rr) < 1.0
            rgb[ring] = TARGET_RGB
        return rgb


def save_png(image: np.ndarray, path: str | Path) -> Path:
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(image).save(path)
    return path


def save_gif(frames, path: str | Path, fps: float = 7.5) -> Path:
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imgs = [Image.fromarray(f) for f in frames]
    imgs[0].save(path, save_all=True, append_images=imgs[1:], duration=int(1000 / fps), loop=0)
    return path


def record_episode(env, policy, env_index: int = 0, steps: int | None = None,
                   size_px: int = 400, every: int = 1) -> list[np.ndarray]:
    """Reset ``env``, run ``policy`` and draw sub-environment ``env_index`` every ``every``
    steps until its episode ends (or ``steps``)."""
    obs, _ = env.reset()
    renderer = FluoroRenderer(env.tree_of(env_index), env.config.view, size_px)
    radii = [s.radius for s in env.specs]

    def draw():
        return renderer.frame(env.devices_now(env_index), radii,
                              env._target_point[env_index].cpu().numpy(),
                              float(env._target_radius[env_index]))

    frames = [draw()]
    for k in range(steps or env.max_steps):
        obs, _, te, tr, info = env.step(policy(obs, env))
        if bool(te[env_index] | tr[env_index]):
            break
        if k % every == 0:
            frames.append(draw())
    return frames
