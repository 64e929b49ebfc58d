"""Seats and bases shared by the chair and stool generators: a seat (square
with rounded corners, or round), legs (straight or splayed, square or
round, with or without stretchers), a column on a star base with casters,
and a sled (two bent runners).  Every part is closed; legs, columns and
runners reach into the seat, so seat and base form one solid.

All in the recipes' frame (y up, floor at y = 0, seat centred on the y
axis, its front edge towards +z); the generators turn the finished model to
the object frame (:func:`geometry.turn_to_front`).
"""

from __future__ import annotations

import numpy as np

from .geometry import (box, cylinder, fillet_path, jitter_color, post, prism, rounded_rect, sphere,
                       tube)

WOOD = np.array([[0.55, 0.36, 0.20], [0.70, 0.52, 0.32], [0.36, 0.22, 0.12], [0.82, 0.68, 0.48]])
METAL = np.array([[0.12, 0.12, 0.13], [0.65, 0.66, 0.68], [0.85, 0.85, 0.83]])
FABRIC = np.array([[0.75, 0.15, 0.12], [0.15, 0.30, 0.65], [0.20, 0.50, 0.30], [0.90, 0.88, 0.82],
                   [0.20, 0.20, 0.22], [0.90, 0.62, 0.15], [0.50, 0.50, 0.52]])


def color(rng, palette):
    """A colour of ``palette`` ((P, 3) RGB in [0, 1]), slightly jittered."""
    return jitter_color(rng, palette[rng.integers(len(palette))], 0.06)


def seat(shape, W, D, h, ts, color):
    """The seat: ``shape`` square (W wide along x, D deep along z, rounded
    corners) or round (diameter W), its top at y = h, ``ts`` thick."""
    if shape == "round":
        return cylinder([0, h - ts, 0], [0, h, 0], W / 2, color, sections=40)
    outline = rounded_rect(W, D, min(W, D) * 0.12, n=4)
    # prism along y: outline coordinates are (x, z).
    return prism(outline, h - ts, h, color, axis=1)


def legs(d, shape, W, D, h, ts, tmin, color, n=4):
    """``n`` (3 or 4) legs under the seat, square or round, straight or
    splayed, with stretchers between them or not.  ``d``: the model's
    :class:`geometry.Draws` (``leg_thickness`` may be overridden).
    Returns (parts, params)."""
    rng = d.rng
    t = d.uniform("leg_thickness", max(tmin, 0.032), 0.065)
    round_legs = bool(rng.random() < 0.45)
    taper = rng.uniform(0.6, 1.0)
    splay = rng.uniform(0.0, 0.06) if rng.random() < 0.5 else 0.0
    inset = rng.uniform(0.0, 0.05)
    if shape == "round" or n == 3:
        r = min(W, D) / 2 * 0.72 - inset
        first = np.pi / 4 if n == 4 else np.pi / 2
        corners = [(r * np.cos(a), r * np.sin(a)) for a in first + 2 * np.pi / n * np.arange(n)]
    else:
        x, z = W / 2 - inset - t / 2 - 0.01, D / 2 - inset - t / 2 - 0.01
        corners = [(x, z), (-x, z), (-x, -z), (x, -z)]
    top_y = h - ts / 2
    parts, feet = [], []
    for cx, cz in corners:
        u = np.array([cx, cz]) / np.hypot(cx, cz)
        fx, fz = cx + splay * u[0], cz + splay * u[1]
        feet.append(((fx, fz), (cx, cz)))
        parts.append(post([fx, 0.0, fz], [cx, top_y, cz], t * taper, t, color, round_section=round_legs))
    stretcher = bool(rng.random() < 0.45)
    if stretcher:
        ys = h * rng.uniform(0.15, 0.35)
        f = ys / top_y
        pts = [np.array([fx + (cx - fx) * f, ys, fz + (cz - fz) * f]) for (fx, fz), (cx, cz) in feet]
        rr = max(tmin / 2, t * 0.3)
        for a in range(n):
            parts.append(cylinder(pts[a], pts[(a + 1) % n], rr, color, sections=12))
    return parts, {"legs": n, "leg_thickness": t, "round_legs": round_legs, "leg_taper": taper,
                   "leg_splay": splay, "stretchers": stretcher}


def column_star(rng, W, h, ts, tmin, color, caster_color):
    """A central column on a star base of 4 or 5 arms with casters.
    Returns (parts, params)."""
    rc = rng.uniform(0.022, 0.045)
    n_arms = int(rng.choice([4, 5, 5, 5]))
    reach = max(W / 2, 0.2) * rng.uniform(0.95, 1.3)
    r_caster = rng.uniform(max(tmin / 2, 0.022), 0.035)
    arm_r = max(tmin / 2, rng.uniform(0.016, 0.028))
    hub_y = 2 * r_caster + arm_r + rng.uniform(0.01, 0.06)
    parts = [cylinder([0, hub_y - arm_r * 1.5, 0], [0, h - ts / 2, 0], rc, color),
             cylinder([0, hub_y - arm_r * 1.5, 0], [0, hub_y + arm_r * 1.5, 0], rc * 1.7, color)]
    plate = rng.uniform(0.3, 0.6) * W
    parts.append(box([0, h - ts - 0.012, 0], [plate, 0.035, plate], color))
    for k in range(n_arms):
        a = np.pi / 2 + 2 * np.pi * k / n_arms
        end = np.array([reach * np.cos(a), 2 * r_caster + arm_r * 0.3, reach * np.sin(a)])
        parts.append(cylinder([0, hub_y, 0], end, arm_r, color, sections=12))
        parts.append(sphere([end[0], r_caster, end[2]], r_caster, caster_color, subdivisions=1))
    return parts, {"column_radius": rc, "star_arms": n_arms, "star_reach": reach,
                   "caster_radius": r_caster}


def sled(rng, shape, W, D, h, ts, tmin, color):
    """Two runners, each bent from under the seat's front down to the floor,
    back along it and up under the seat's back.  Returns (parts, params)."""
    rt = rng.uniform(max(tmin / 2, 0.015), 0.028)
    inset = rng.uniform(0.0, 0.06)
    front_out = rng.uniform(-0.04, 0.08)
    back_out = rng.uniform(-0.04, 0.1)
    a = rng.uniform(0.05, 0.15) * D
    x = W / 2 - inset - rt
    if shape == "round":  # the runners' tops must end under the round seat
        x = min(x, np.sqrt((W / 2) ** 2 - (D / 2 - a) ** 2) - rt - 0.005)
    y_top = h - ts / 2
    corner = rng.uniform(0.04, 0.1)
    parts = []
    for sx in (1.0, -1.0):
        pts = [[sx * x, y_top, D / 2 - a], [sx * x, rt, D / 2 + front_out],
               [sx * x, rt, -D / 2 - back_out], [sx * x, y_top, -D / 2 + a]]
        path = fillet_path(pts, corner, n=6)
        parts.append(tube(path, rt, color, sides=12))
    return parts, {"runner_radius": rt, "runner_front": front_out, "runner_back": back_out}
