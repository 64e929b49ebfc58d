"""Procedural chairs: a seat, a base and a back on every model, arms on some.

Styles: the base is legs (straight or splayed, square or round, with or
without stretchers), a central column on a star base with casters, or a sled
(two bent runners); the back is solid (a panel, possibly raised on posts) or
slatted (vertical or horizontal slats between two posts); arms are absent,
open (a rest on a post) or panels; the seat is square (rounded corners) or
round.  Proportions vary continuously within a style.  Stools, with no
back, are their own category (:mod:`.stool`).

Canonical frame (CONVENTIONS): y up, floor at y = 0, the seat's front edge
towards -z and the back on +z, arms on +-x, so the az = 0 camera on +z sees
the chair from behind and the az = 180 camera sees its front.  (The recipe
builds the chair facing +z and turns it, :func:`geometry.turn_to_front`.)
Every part is closed; parts overlap (legs reach into the seat, the back
into the seat) so the chair is one connected solid.

Overrides (``generate(rng, overrides={...})``): the styles ``base``,
``back``, ``arms``, ``seat`` and the proportions of :data:`OVERRIDES`, in
the generator's units as ``params`` records them (in the catalogue a seat
is 0.38-0.6 wide and its top 0.38-0.52 high; the back rises 0.28-0.62 above
it): ``seat_width``, ``seat_depth`` (square seats; a round one is as deep
as wide), ``seat_height`` (y of the seat's top), ``seat_thickness``,
``back_height`` (above the seat), ``back_width``, ``back_thickness``,
``back_tilt_deg``, ``leg_thickness`` (leg bases) and ``arm_height`` (above
the seat).  Values derived from an overridden one follow it (the back's
width is drawn as a fraction of the seat's).  A seat thicker than its
height, or a back wider than 1.5 seats, raises ValueError.
"""

from __future__ import annotations

import numpy as np

from .geometry import (Draws, assemble, box, jsonable, prism, rotation, rounded_rect, transformed,
                       turn_to_front)
from .seating import FABRIC, METAL, WOOD, color, column_star, legs, seat, sled

BASE_STYLES = ("four_legs", "column_star", "sled")
BACK_STYLES = ("solid", "slatted")
ARM_STYLES = ("none", "open", "panel")
SEAT_STYLES = ("square", "round")

OVERRIDES = {
    "base": BASE_STYLES, "back": BACK_STYLES, "arms": ARM_STYLES, "seat": SEAT_STYLES,
    "seat_width": (0.1, 5.0), "seat_depth": (0.1, 5.0), "seat_height": (0.05, 5.0),
    "seat_thickness": (0.005, 0.5), "back_height": (0.05, 5.0), "back_width": (0.05, 7.5),
    "back_thickness": (0.005, 0.5), "back_tilt_deg": (0.0, 40.0), "leg_thickness": (0.005, 0.5),
    "arm_height": (0.02, 2.0),
}
"""What ``generate``'s overrides may set: style names, or (lo, hi) of a number."""


def _back(d, style, W, D, h, ts, hb, tmin, color, frame_color):
    """The back (rising ``hb`` above the seat's top at y = h, on the seat's
    back edge at z = -D/2 of the recipe frame).  Returns (parts, params)."""
    rng = d.rng
    tb = d.uniform("back_thickness", max(tmin, 0.03), 0.07)
    tilt = np.radians(d.uniform("back_tilt_deg", 0.0, 18.0))
    Wb = d.value("back_width", W * rng.uniform(0.78, 1.0))
    zc = -D / 2 + tb / 2 + 0.005
    y0 = h - ts * 0.6
    parts = []
    info = {"back_height": hb, "back_thickness": tb, "back_tilt_deg": float(np.degrees(tilt)),
            "back_width": Wb}
    if style == "solid":
        gap = hb * rng.uniform(0.0, 0.3) if rng.random() < 0.4 else 0.0
        panel_h = hb - gap
        corner = rng.uniform(0.02, 0.5) * min(Wb, panel_h)
        outline = rounded_rect(Wb, panel_h, corner, n=5, center=(0.0, h + gap + panel_h / 2))
        parts.append(prism(outline, zc - tb / 2, zc + tb / 2, color, axis=2))
        if gap > 0:
            tp = max(tmin, 0.035)
            for sx in (1, -1):
                px = sx * (Wb / 2 - max(corner, tp))
                parts.append(box([px, (y0 + h + gap + panel_h / 2) / 2, zc],
                                 [tp, h + gap + panel_h / 2 - y0, tp], frame_color))
        info["back_gap"] = gap
        info["back_corner"] = corner
    else:
        parts, slats = _slatted(rng, Wb, h, hb, tb, zc, y0, tmin, color, frame_color)
        info.update(slats)
    pivot = [0.0, h, zc]
    for p in parts:
        transformed(p, rotation([1, 0, 0], -tilt, pivot))
    return parts, info


def _slatted(rng, Wb, h, hb, tb, zc, y0, tmin, color, frame_color):
    """Two posts, a top rail and vertical or horizontal slats between them."""
    tp = rng.uniform(max(tmin, 0.03), 0.05)
    rail = rng.uniform(0.05, 0.12)
    parts = [box([sx * (Wb / 2 - tp / 2), (y0 + h + hb) / 2, zc], [tp, h + hb - y0, tb], frame_color)
             for sx in (1, -1)]
    parts.append(box([0, h + hb - rail / 2, zc], [Wb, rail, tb], frame_color))
    inner = Wb - 2 * tp
    vertical = bool(rng.random() < 0.55)
    if vertical:
        ws = rng.uniform(max(tmin, 0.03), 0.08)
        n_max = max(1, int((inner + 0.04) // (ws + 0.04)))
        n = int(rng.integers(1, min(n_max, 6) + 1))
        gap = (inner - n * ws) / (n + 1)
        y_low = h + rng.uniform(0.0, 0.12) * hb
        for i in range(n):
            x = -inner / 2 + gap + ws / 2 + i * (ws + gap)
            parts.append(box([x, (y_low + h + hb - rail / 2) / 2, zc],
                             [ws, h + hb - rail / 2 - y_low + 0.01, tb * 0.8], color))
    else:
        hs = rng.uniform(max(tmin, 0.035), 0.08)
        span = hb - rail
        n_max = max(1, int((span - 0.04) // (hs + 0.04)))
        n = int(rng.integers(1, min(n_max, 4) + 1))
        gap = (span - n * hs) / (n + 1)
        for i in range(n):
            y = h + span - gap - hs / 2 - i * (hs + gap)
            parts.append(box([0, y, zc], [inner + 0.01, hs, tb * 0.8], color))
    return parts, {"post_thickness": tp, "top_rail": rail,
                   "slats": "vertical" if vertical else "horizontal", "n_slats": n}


def _arms(d, style, W, D, h, tmin, color):
    """Two arm rests on +-x, on posts (open) or panels."""
    rng = d.rng
    ha = d.uniform("arm_height", 0.17, 0.28)
    ta = rng.uniform(max(tmin, 0.035), 0.07)
    wa = rng.uniform(max(tmin, 0.04), 0.08)
    front = D / 2 - rng.uniform(0.0, 0.08)
    back = -D / 2 + 0.01
    parts = []
    for sx in (1, -1):
        x = sx * (W / 2 - wa / 2 + rng.uniform(0, 0.01))
        parts.append(box([x, h + ha - ta / 2, (front + back) / 2], [wa, ta, front - back], color))
        if style == "open":
            tp = max(tmin, wa * 0.7)
            zp = front - tp / 2 - 0.01
            parts.append(box([x, h + ha / 2 - 0.01, zp], [tp, ha + 0.02, tp], color))
        else:
            pw = max(tmin, wa * 0.6)
            parts.append(box([x, h + ha / 2 - 0.01, (front + back) / 2], [pw, ha + 0.02, front - back],
                             color))
    return parts, {"arm_height": ha, "arm_thickness": ta, "arm_width": wa}


def generate(rng: np.random.Generator, overrides: dict | None = None):
    """One chair from ``rng``; ``overrides`` replace drawn styles and
    proportions (module docstring).  Returns (mesh, params).

    params holds the styles (``base``, ``back``, ``arms``, ``seat``), the
    proportions, ``seat_height`` (y of the seat's top) and ``parts``: role ->
    [first_face, stop_face) for the roles seat, base, back, arms.
    """
    d = Draws(rng, overrides, OVERRIDES)
    base = d.pick("base", BASE_STYLES, (0.45, 0.3, 0.25))
    back = d.pick("back", BACK_STYLES, (0.55, 0.45))
    arms = d.pick("arms", ARM_STYLES, (0.5, 0.3, 0.2))
    shape = d.pick("seat", SEAT_STYLES, (0.8, 0.2))
    W = d.uniform("seat_width", 0.38, 0.6)
    depth = W * rng.uniform(0.8, 1.2)
    D = W if shape == "round" else d.value("seat_depth", depth)
    h = d.uniform("seat_height", 0.38, 0.52)
    ts = d.uniform("seat_thickness", 0.035, 0.09)
    hb = d.uniform("back_height", 0.28, 0.62)
    if ts >= h:
        raise ValueError(f"seat_thickness {ts:g} is not below the seat's height {h:g}")
    # Parts at least ~0.8 voxel cells thick (32 per longest side).
    tmin = max(W, D, h + hb) / 40.0

    seat_color = color(rng, FABRIC if rng.random() < 0.55 else WOOD)
    frame_color = color(rng, METAL if base == "column_star" or rng.random() < 0.35 else WOOD)
    back_color = seat_color if rng.random() < 0.7 else frame_color

    parts = [("seat", seat(shape, W, D, h, ts, seat_color))]
    params = {"base": base, "back": back, "arms": arms, "seat": shape, "seat_width": W,
              "seat_depth": D, "seat_height": h, "seat_thickness": ts}
    if base == "four_legs":
        base_parts, info = legs(d, shape, W, D, h, ts, tmin, frame_color)
    elif base == "column_star":
        base_parts, info = column_star(rng, W, h, ts, tmin, frame_color, color(rng, METAL[:1]))
    else:
        base_parts, info = sled(rng, shape, W, D, h, ts, tmin, frame_color)
    parts += [("base", p) for p in base_parts]
    params.update(info)
    back_parts, info = _back(d, back, W, D, h, ts, hb, tmin, back_color, frame_color)
    if info["back_width"] > 1.5 * W:
        raise ValueError(f"back_width {info['back_width']:g} is over 1.5 seat widths ({W:g})")
    parts += [("back", p) for p in back_parts]
    params.update(info)
    if arms != "none":
        arm_parts, info = _arms(d, arms, W, D, h, tmin, frame_color if rng.random() < 0.6 else seat_color)
        parts += [("arms", p) for p in arm_parts]
        params.update(info)
    mesh, ranges = assemble(parts)
    params["parts"] = ranges
    d.finish(params)
    return turn_to_front(mesh), jsonable(params)
