"""Rendered snapshots of a scene, headless: PyBullet's TinyRenderer (``p.getCameraImage``).

:func:`snapshot` renders one RGB image (:func:`cropped_snapshot`: cut to given bodies); :func:`save_strip` writes a row of images as a PNG with
matplotlib (titled with their times); :func:`save_gif` writes an animated GIF with Pillow (a
matplotlib dependency), or matplotlib's animation writer if Pillow is missing.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["Camera", "snapshot", "save_strip", "save_gif", "cropped_snapshot"]


@dataclass
class Camera:
    """A look-at camera (PyBullet's ``computeViewMatrixFromYawPitchRoll``).

    Attributes
    ----------
    target : sequence of float (3,), default (0.55, 0.0, 0.05)
        The point looked at (m, world frame).
    distance : float, default 1.3
        Distance of the camera from ``target`` (m).
    yaw : float, default 90.0
        Camera yaw (deg).
    pitch : float, default -45.0
        Camera pitch (deg).
    width : int, default 320
        Image width (px).
    height : int, default 240
        Image height (px).
    fov : float, default 50.0
        Vertical field of view (deg).
    """
    target: Sequence[float] = (0.55, 0.0, 0.05)
    distance: float = 1.3
    yaw: float = 90.0
    pitch: float = -45.0
    width: int = 320
    height: int = 240
    fov: float = 50.0


def snapshot(scene, camera: Camera | None = None) -> np.ndarray:
    """RGB image of ``scene`` rendered by PyBullet's TinyRenderer.

    Parameters
    ----------
    scene : object
        Anything with a PyBullet module ``p`` and a physics client id ``cid`` (a :class:`Scene`,
        a :class:`RobotSim`).
    camera : Camera, optional
        The view; ``Camera()`` if None.

    Returns
    -------
    numpy.ndarray (height, width, 3)
        The image, uint8 RGB (``camera.height`` x ``camera.width`` px).
    """
    cam = camera or Camera()
    p, cid = scene.p, scene.cid
    view = p.computeViewMatrixFromYawPitchRoll(list(cam.target), cam.distance, cam.yaw, cam.pitch, 0.0, 2,
                                               physicsClientId=cid)
    proj = p.computeProjectionMatrixFOV(cam.fov, cam.width / cam.height, 0.05, 5.0, physicsClientId=cid)
    _, _, rgba, _, _ = p.getCameraImage(cam.width, cam.height, view, proj, renderer=p.ER_TINY_RENDERER,
                                        physicsClientId=cid)
    return np.asarray(rgba, dtype=np.uint8).reshape(cam.height, cam.width, 4)[..., :3].copy()


def save_strip(images: Sequence[np.ndarray], path, times: Sequence[float] | None = None, title: str = "") -> Path:
    """A row of images as one PNG (matplotlib, 90 dpi); each panel titled with its time (s).

    Parameters
    ----------
    images : sequence of numpy.ndarray (h, w, 3)
        The ``n`` panels, uint8 RGB.
    path : str or path-like
        The PNG file written.
    times : sequence of float (n,), optional
        Time of each image (s), the panels' titles; without it the panels are titled ``frame i``.
    title : str, default ""
        Figure title (none if empty).

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    ValueError
        If ``images`` is empty.
    """
    import matplotlib
    import matplotlib.pyplot as plt
    if not len(images):
        raise ValueError("images: empty")
    n = len(images)
    fig, axes = plt.subplots(1, n, figsize=(2.6 * n, 2.4), squeeze=False)
    for i, (ax, im) in enumerate(zip(axes[0], images)):
        ax.imshow(im)
        ax.set_title(f"t = {times[i]:.1f} s" if times is not None else f"frame {i}", fontsize=9)
        ax.set_axis_off()
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    del matplotlib
    return path


def save_gif(images: Sequence[np.ndarray], path, fps: float = 5.0) -> Path:
    """An animated GIF of ``images`` at ``fps`` frames per second, looping.

    Written with Pillow, or matplotlib's animation writer if Pillow is missing.

    Parameters
    ----------
    images : sequence of numpy.ndarray (h, w, 3)
        The frames, uint8 RGB.
    path : str or path-like
        The GIF file written.
    fps : float, default 5.0
        Frames per second (each frame shown ``int(1000 / fps)`` ms).

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    ValueError
        If ``images`` is empty.
    """
    path = Path(path)
    if not len(images):
        raise ValueError("images: empty")
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover
        import matplotlib.pyplot as plt
        from matplotlib.animation import FuncAnimation, PillowWriter
        fig, ax = plt.subplots()
        art = ax.imshow(images[0])
        ax.set_axis_off()
        FuncAnimation(fig, lambda i: art.set_data(images[i]), frames=len(images)).save(path, writer=PillowWriter(fps=fps))
        plt.close(fig)
        return path
    frames = [Image.fromarray(np.asarray(im, dtype=np.uint8)) for im in images]
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)
    return path


def cropped_snapshot(scene, camera: Camera | None = None, bodies: Sequence[int] = (), margin: float = 0.05
                     ) -> np.ndarray:
    """RGB image of ``scene`` cropped to the pixels showing ``bodies``.

    The pixels are read from the renderer's segmentation mask; the crop is their bounding box
    widened by ``margin`` of the image size on each side (the whole image if none is visible).

    Parameters
    ----------
    scene : object
        Anything with a PyBullet module ``p`` and a physics client id ``cid``.
    camera : Camera, optional
        The view; ``Camera()`` if None.
    bodies : sequence of int, default ()
        PyBullet body ids, e.g. the robot and what it holds (none: the whole image).
    margin : float, default 0.05
        Widening of the crop on each side, as a fraction of the image height (rows) and width
        (columns).

    Returns
    -------
    numpy.ndarray (h, w, 3)
        The cropped image, uint8 RGB, ``h <= camera.height``, ``w <= camera.width``.
    """
    cam = camera or Camera()
    p, cid = scene.p, scene.cid
    view = p.computeViewMatrixFromYawPitchRoll(list(cam.target), cam.distance, cam.yaw, cam.pitch, 0.0, 2,
                                               physicsClientId=cid)
    proj = p.computeProjectionMatrixFOV(cam.fov, cam.width / cam.height, 0.05, 5.0, physicsClientId=cid)
    _, _, rgba, _, seg = p.getCameraImage(cam.width, cam.height, view, proj, renderer=p.ER_TINY_RENDERER,
                                          physicsClientId=cid)
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(cam.height, cam.width, 4)[..., :3]
    seg = np.asarray(seg).reshape(cam.height, cam.width)
    rows, cols = np.nonzero(np.isin(seg & ((1 << 24) - 1), list(bodies))) if len(bodies) else ((), ())
    if not len(rows):
        return rgb.copy()
    mh, mw = int(margin * cam.height), int(margin * cam.width)
    r0, r1 = max(0, rows.min() - mh), min(cam.height, rows.max() + 1 + mh)
    c0, c1 = max(0, cols.min() - mw), min(cam.width, cols.max() + 1 + mw)
    return rgb[r0:r1, c0:c1].copy()
