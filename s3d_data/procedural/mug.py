"""Procedural mugs: straight, tapered or barrel bodies with round, square or
D-shaped handles.

Canonical frame (CONVENTIONS): y up, base on y = 0, the axis of the body on
the y axis.  A mug has no front; the generator fixes one by its handle,
which points to +x (seen on the right from the az = 0 camera on +z, on the
left from the az = 180 camera that faces the object frame's front, -z).

Overrides (``generate(rng, overrides={...})``): the drawn styles ``body``
(:data:`BODY_STYLES`) and ``handle`` (:data:`HANDLE_STYLES`), and the
proportions of :data:`OVERRIDES`, in the generator's units as ``params``
records them (a mug's radius is 0.32-0.5 and its height 0.6-1.25 in the
catalogue): ``radius``, ``height``, ``wall`` (thickness), ``bottom``
(thickness), ``taper`` (bottom radius / top radius, tapered bodies),
``bulge`` (barrel bodies), ``handle_top`` and ``handle_bottom`` (heights of
the handle's ends), ``handle_reach`` (how far it stands off the wall),
``handle_thickness`` and ``handle_aspect`` (its cross-section).  Values
derived from an overridden one follow it (the wall is drawn as a fraction
of the radius).  Overrides break no rule of the geometry: a wall thicker
than half the radius, a bottom thicker than half the height or a handle
whose ends leave the body's height raise ValueError.
"""

from __future__ import annotations

import numpy as np

from .geometry import Draws, combine, jitter_color, lathe, tube

BODY_STYLES = ("straight", "tapered", "barrel")
HANDLE_STYLES = ("round", "square", "d")

OVERRIDES = {
    "body": BODY_STYLES, "handle": HANDLE_STYLES,
    "radius": (0.01, 10.0), "height": (0.01, 20.0), "wall": (1e-3, 5.0), "bottom": (1e-3, 10.0),
    "taper": (0.2, 1.0), "bulge": (0.0, 0.5), "handle_top": (0.0, 20.0),
    "handle_bottom": (0.0, 20.0), "handle_reach": (1e-3, 10.0), "handle_thickness": (1e-3, 5.0),
    "handle_aspect": (0.3, 3.0),
}
"""What ``generate``'s overrides may set: style names, or (lo, hi) of a number."""

_PALETTE = np.array([
    [0.92, 0.92, 0.90], [0.80, 0.15, 0.12], [0.15, 0.30, 0.70], [0.20, 0.55, 0.30],
    [0.95, 0.75, 0.20], [0.10, 0.10, 0.12], [0.55, 0.35, 0.25], [0.60, 0.80, 0.85],
])


def _outer_radius(style, R, H, taper, bulge):
    if style == "straight":
        return lambda y: np.full_like(y, R)
    if style == "tapered":
        return lambda y: R * (taper + (1 - taper) * y / H)
    return lambda y: R * (1 + bulge * np.sin(np.pi * y / H))


def _rounded_rect_path(x0, x1, y_top, y_bot, corner, n=10):
    """Handle centre-line: out along y_top, down at x1, back along y_bot."""
    q = np.linspace(0, np.pi / 2, n)
    top = np.stack([x1 - corner + corner * np.sin(q), y_top - corner + corner * np.cos(q)], 1)
    bot = np.stack([x1 - corner + corner * np.cos(q), y_bot + corner - corner * np.sin(q)], 1)
    pts = [[x0, y_top]]
    pts += list(np.linspace([x0, y_top], top[0], 4)[1:-1])
    pts += list(top)
    pts += list(np.linspace(top[-1], bot[0], 6)[1:-1])
    pts += list(bot)
    pts += list(np.linspace(bot[-1], [x0, y_bot], 4)[1:])
    return np.asarray(pts)


def generate(rng: np.random.Generator, overrides: dict | None = None):
    """One mug from ``rng``; ``overrides`` replace drawn styles and
    proportions (module docstring).

    Returns (mesh, params): mesh is a trimesh of two closed parts (body, handle)
    with face colours, in arbitrary scale (the pipeline normalises); params is
    a JSON-able dict of the drawn style and proportions.  Without overrides
    the draws are those of every earlier version (the same bytes).
    """
    d = Draws(rng, overrides, OVERRIDES)
    body_style = d.pick("body", BODY_STYLES)
    handle_style = d.pick("handle", HANDLE_STYLES)
    R = d.uniform("radius", 0.32, 0.5)
    H = d.uniform("height", 0.6, 1.25)
    wall = d.value("wall", R * rng.uniform(0.07, 0.15))
    bottom = d.value("bottom", wall * rng.uniform(1.0, 1.8))
    taper = rng.uniform(0.62, 0.88)
    bulge = rng.uniform(0.08, 0.2)
    if body_style == "tapered":
        taper = d.value("taper", taper)
    if body_style == "barrel":
        bulge = d.value("bulge", bulge)
    r_out = _outer_radius(body_style, R, H, taper, bulge)

    ys = np.linspace(0, H, 17)
    inner_ys = np.linspace(H, bottom, 17)
    profile = np.concatenate([
        [[0.0, 0.0]],
        np.stack([r_out(ys), ys], 1),
        np.stack([r_out(inner_ys) - wall, inner_ys], 1),
        [[0.0, bottom]],
    ])

    y_top = d.value("handle_top", H * rng.uniform(0.7, 0.86))
    y_bot = d.value("handle_bottom", H * rng.uniform(0.16, 0.36))
    reach = d.value("handle_reach", R * rng.uniform(0.35, 0.65))
    thick = d.value("handle_thickness", R * rng.uniform(0.055, 0.1))
    aspect = d.uniform("handle_aspect", 1.0, 1.8)
    _check(R, H, wall, bottom, y_top, y_bot, thick)
    # Both ends start inside the wall so the handle is joined to the body.
    x_in_top = float(r_out(np.array([y_top]))[0]) - wall / 2
    x_in_bot = float(r_out(np.array([y_bot]))[0]) - wall / 2
    x_out = max(x_in_top, x_in_bot) + wall / 2 + reach
    if handle_style == "round":
        q = np.linspace(np.pi / 2, -np.pi / 2, 25)
        yc, ry = (y_top + y_bot) / 2, (y_top - y_bot) / 2
        xc = (x_in_top + x_in_bot) / 2 + wall / 2
        arc = np.stack([xc + (x_out - xc) * np.cos(q), yc + ry * np.sin(q)], 1)
        path2 = np.concatenate([[[x_in_top, y_top]], arc[1:-1], [[x_in_bot, y_bot]]])
    else:
        span = y_top - y_bot
        corner = min(reach, span / 2) * (0.25 if handle_style == "square" else 0.95)
        path2 = _rounded_rect_path(x_in_top, x_out, y_top, y_bot, corner)
        path2[-1, 0] = x_in_bot
    path = np.concatenate([path2, np.zeros((len(path2), 1))], 1)

    body_color = jitter_color(rng, _PALETTE[rng.integers(len(_PALETTE))])
    handle_color = body_color if rng.random() < 0.6 else jitter_color(rng, _PALETTE[rng.integers(len(_PALETTE))])
    body = lathe(profile, body_color)
    handle = tube(path, thick, handle_color, aspect=aspect)
    params = {
        "body": body_style, "handle": handle_style, "radius": R, "height": H,
        "wall": wall, "bottom": bottom, "handle_reach": reach, "handle_thickness": thick,
        "handle_aspect": aspect, "handle_top": y_top, "handle_bottom": y_bot,
    }
    if body_style == "tapered":
        params["taper"] = taper
    if body_style == "barrel":
        params["bulge"] = bulge
    d.finish(params)
    return combine([body, handle]), params


def _check(R, H, wall, bottom, y_top, y_bot, thick):
    """ValueError for proportions (overridden ones) the geometry cannot build."""
    if wall > 0.5 * R:
        raise ValueError(f"wall {wall:g} is thicker than half the radius {R:g}")
    if bottom > 0.5 * H:
        raise ValueError(f"bottom {bottom:g} is thicker than half the height {H:g}")
    if not 0 < y_bot < y_top < H:
        raise ValueError(f"the handle's ends (handle_bottom {y_bot:g}, handle_top {y_top:g}) "
                         f"must lie in order between the base and the rim {H:g}")
    if 2 * thick >= y_top - y_bot:
        raise ValueError(f"handle_thickness {thick:g} is too thick for a handle "
                         f"{y_top - y_bot:g} high")
