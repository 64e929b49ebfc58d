"""Procedural stools: a seat on a base, no back and no arms.

Styles: the base is four or three legs (straight or splayed, square or
round, with or without stretchers), a pedestal (a column on a disc foot,
with a footrest ring on tall stools) or a column on a star base with
casters (an office stool); the seat is round or square (rounded corners).
Heights run from a low stool to a bar stool; proportions vary continuously.

Canonical frame (CONVENTIONS): y up, floor at y = 0, the seat centred on
the y axis.  A stool has no front; the generator fixes one: a square
seat's sides face +-x and +-z, and of three legs one stands at the front,
-z.  So a stool's azimuth is defined only up to its symmetry (a quarter
turn for a square seat on four legs, any turn for a round one).  Every
part is closed; parts overlap so the stool is one connected solid.
"""

from __future__ import annotations

import numpy as np

from .geometry import (Draws, assemble, cylinder, jsonable, lathe, pick, tube, turn_to_front)
from .seating import FABRIC, METAL, WOOD, color, column_star, legs, seat

BASE_STYLES = ("four_legs", "three_legs", "pedestal", "column_star")
SEAT_STYLES = ("round", "square")


def _pedestal(rng, W, h, ts, tmin, color):
    """A column on a disc foot; tall stools get a footrest ring on spokes."""
    rc = rng.uniform(max(tmin, 0.02), 0.04)
    foot = max(W / 2, 0.12) * rng.uniform(0.7, 1.0)
    ft = max(tmin, rng.uniform(0.015, 0.035))
    prof = [[0, 0], [foot, 0], [foot, ft * 0.6], [foot * 0.5, ft], [rc * 1.3, ft * 1.8], [0, ft * 1.8]]
    parts = [lathe(prof, color, sections=40), cylinder([0, ft, 0], [0, h - ts / 2, 0], rc, color)]
    info = {"column_radius": rc, "foot_radius": foot}
    if h > 0.6 and rng.random() < 0.7:
        y = h * rng.uniform(0.3, 0.45)
        rr = W / 2 * rng.uniform(0.7, 0.95)
        tr = max(tmin / 2, rng.uniform(0.01, 0.016))
        q = np.linspace(0, 2 * np.pi * (1 + 1 / 24), 50)  # the ends overlap: a closed ring
        parts.append(tube(np.stack([rr * np.cos(q), np.full_like(q, y), rr * np.sin(q)], 1), tr,
                          color, sides=10))
        for a in np.pi / 4 + np.pi / 2 * np.arange(4):
            parts.append(cylinder([0, y, 0], [rr * np.cos(a), y, rr * np.sin(a)], tr * 0.9, color,
                                  sections=10))
        info.update({"footrest_height": y, "footrest_radius": rr})
    return parts, info


def generate(rng: np.random.Generator):
    """One stool from ``rng``: (mesh, params).

    params holds the styles (``base``, ``seat``), the proportions,
    ``seat_height`` (y of the seat's top) and ``parts``: role ->
    [first_face, stop_face) for the roles seat and base.
    """
    d = Draws(rng, None, {})
    base = pick(rng, BASE_STYLES, (0.4, 0.2, 0.25, 0.15))
    shape = pick(rng, SEAT_STYLES, (0.6, 0.4))
    W = rng.uniform(0.3, 0.46)
    D = W if shape == "round" else W * rng.uniform(0.85, 1.15)
    h = rng.uniform(0.42, 0.85)
    ts = rng.uniform(0.035, 0.09)
    tmin = max(W, D, h) / 40.0

    seat_color = color(rng, FABRIC if rng.random() < 0.5 else WOOD)
    frame_color = color(rng, METAL if base in ("column_star", "pedestal") or rng.random() < 0.35
                        else WOOD)
    parts = [("seat", seat(shape, W, D, h, ts, seat_color))]
    params = {"base": base, "seat": shape, "seat_width": W, "seat_depth": D, "seat_height": h,
              "seat_thickness": ts}
    if base in ("four_legs", "three_legs"):
        base_parts, info = legs(d, shape, W, D, h, ts, tmin, frame_color,
                                n=4 if base == "four_legs" else 3)
    elif base == "pedestal":
        base_parts, info = _pedestal(rng, W, h, ts, tmin, frame_color)
    else:
        base_parts, info = column_star(rng, W, h, ts, tmin, frame_color, color(rng, METAL[:1]))
    parts += [("base", p) for p in base_parts]
    params.update(info)
    mesh, ranges = assemble(parts)
    params["parts"] = ranges
    return turn_to_front(mesh), jsonable(params)
