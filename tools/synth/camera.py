"""Mono camera images by ray casting with Lambert shading, sky and haze, as raw Bayer frames.

The Grasshopper2 monos are fisheyes; the synthetic ones are pinholes with the SDK models' focal
length (400 px at 1024 px width, scaled with the image size) and the principal point at the centre.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from tools.synth.materials import albedo
from tools.synth.raycast import MISS, cast
from tools.synth.rig import G_CAMERA_IMAGE, MONO_FOCAL_PX_AT_1024, sensor_poses
from tools.synth.route import Trajectory
from tools.synth.town import Town

MAX_RANGE_M = 250.0


@dataclass(frozen=True)
class Lighting:
    """The light of one drive: unit vector towards the sun (NED), ambient and sun strength, sky tint."""

    sun: np.ndarray
    ambient: float
    diffuse: float
    sky_zenith: np.ndarray
    sky_horizon: np.ndarray


def lighting_for(rng: np.random.Generator) -> Lighting:
    """A plausible January daylight: low sun from the south-ish, mild variation between drives."""
    az = np.radians(rng.uniform(130, 230))
    el = np.radians(rng.uniform(12, 30))
    sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), -np.sin(el)])
    overcast = rng.uniform(0, 0.6)
    zenith = (1 - overcast) * np.array([0.35, 0.55, 0.85]) + overcast * np.array([0.7, 0.72, 0.75])
    horizon = (1 - overcast) * np.array([0.78, 0.85, 0.95]) + overcast * np.array([0.85, 0.86, 0.88])
    return Lighting(sun, 0.45 + 0.15 * overcast, 0.75 * (1 - 0.6 * overcast), zenith, horizon)


@lru_cache(maxsize=4)
def image_rays(width: int, height: int) -> np.ndarray:
    """(H·W, 3) unit ray directions in the camera frame (x forward, y right, z down), row-major."""
    f = MONO_FOCAL_PX_AT_1024 * width / 1024.0
    u = (np.arange(width) + 0.5 - width / 2) / f
    v = (np.arange(height) + 0.5 - height / 2) / f
    uu, vv = np.meshgrid(u, v)
    d_img = np.stack([uu, vv, np.ones_like(uu)], -1).reshape(-1, 3)
    d_cam = d_img @ G_CAMERA_IMAGE[:3, :3].T
    return d_cam / np.linalg.norm(d_cam, axis=1, keepdims=True)


def render(town: Town, traj: Trajectory, sensor: str, t_s: float, width: int, height: int,
           light: Lighting, rng: np.random.Generator, pixel_noise: float = 2.5) -> np.ndarray:
    """The (H, W, 3) uint8 RGB image a camera sees at drive time t_s."""
    rot, pos = sensor_poses(traj, sensor, np.array([t_s]))
    d = image_rays(width, height) @ rot[0].T
    hits = cast(town, pos[0], d, MAX_RANGE_M, ref=pos[0])
    ok = hits.obj != MISS
    t = np.where(ok, hits.t, 0.0)
    p = pos[0] + t[:, None] * d
    col = albedo(town, hits.obj, p, hits.normal)
    shade = light.ambient + light.diffuse * np.maximum(0.0, hits.normal @ light.sun)
    col = col * shade[:, None]
    up = np.clip(-d[:, 2], 0, 1)[:, None]
    sky = light.sky_horizon * (1 - up) + light.sky_zenith * up
    haze = np.exp(-t / 400.0)[:, None]
    col = np.where(ok[:, None], col * haze + light.sky_horizon * (1 - haze), sky)
    img = col.reshape(height, width, 3) * 255.0
    if pixel_noise > 0:
        img = img + rng.normal(0.0, pixel_noise, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)
