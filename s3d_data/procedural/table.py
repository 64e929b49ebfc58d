"""Procedural tables.

Styles: a rectangular, square or round top on four legs (square or round,
straight or tapered, with or without an apron), a pedestal (one central
column, two for long rectangular tops, on a disc or cross foot), a trestle
(two end frames joined by a stretcher) or panel sides (a solid slab at each
end, sometimes with a back panel), with or without a lower shelf.  Heights
run from coffee to dining and bar tables; proportions vary continuously.

Tables are the symmetric case for viewpoint: a rectangular top looks the
same from front and back.  Canonical frame (CONVENTIONS): y up, floor at
y = 0, the long side of a rectangular top along x; a table has hardly a
front, so the generator fixes one: the side without a back panel faces -z
(a back panel, where drawn, is on +z).  (The recipe builds it facing +z and
turns it, :func:`geometry.turn_to_front`.)  Every part is closed; parts
overlap, so a table is one connected solid.
"""

from __future__ import annotations

import numpy as np

from .geometry import (assemble, box, cylinder, jitter_color, jsonable, lathe, pick, post, prism,
                       rounded_rect, turn_to_front)

TOP_STYLES = ("rectangular", "square", "round")
BASE_STYLES = ("four_legs", "pedestal", "trestle", "panel")
SHELF_STYLES = ("none", "shelf")

_WOOD = np.array([[0.55, 0.36, 0.20], [0.70, 0.52, 0.32], [0.36, 0.22, 0.12], [0.82, 0.68, 0.48],
                  [0.62, 0.45, 0.30]])
_TOPS = np.array([[0.93, 0.93, 0.91], [0.20, 0.20, 0.22], [0.60, 0.70, 0.75], [0.75, 0.20, 0.15]])
_METAL = np.array([[0.12, 0.12, 0.13], [0.65, 0.66, 0.68], [0.85, 0.85, 0.83]])


def _color(rng, palette):
    return jitter_color(rng, palette[rng.integers(len(palette))], 0.06)


def _half_depth_at(top, X, Z, x):
    """Half-extent of the top along z at position x (x within the top)."""
    if top == "round":
        return np.sqrt(max(X ** 2 - x ** 2, 0.0))
    return Z


def generate(rng: np.random.Generator):
    """One table from ``rng``: (mesh, params).

    params holds the styles (``top``, ``base``, ``shelf``), the proportions
    (``height`` is the y of the top's upper face) and ``parts``: role ->
    [first_face, stop_face) for top, base, shelf.
    """
    top = pick(rng, TOP_STYLES)
    base = pick(rng, BASE_STYLES, (0.4, 0.25, 0.15, 0.2))
    shelf = pick(rng, SHELF_STYLES, (0.7, 0.3)) if base != "pedestal" else "none"
    if top == "rectangular":
        X = rng.uniform(0.5, 1.0)            # half length (x)
        Z = X * rng.uniform(0.4, 0.8)        # half depth (z)
    elif top == "square":
        X = Z = rng.uniform(0.3, 0.6)
    else:
        X = Z = rng.uniform(0.3, 0.7)        # radius
    H = rng.uniform(0.4, 0.78)
    if base == "pedestal" and rng.random() < 0.3:
        H = rng.uniform(0.9, 1.1)            # bar table
    longest = max(2 * X, H)
    tmin = longest / 40.0
    tt = longest * rng.uniform(0.026, 0.05)  # top thickness

    top_color = _color(rng, _WOOD if rng.random() < 0.6 else _TOPS)
    # The base always differs from the top (a darker shade of the same wood at least).
    base_color = top_color * 0.8 if rng.random() < 0.45 else _color(rng, _WOOD if rng.random() < 0.5 else _METAL)

    parts = []
    if top == "round":
        parts.append(("top", cylinder([0, H - tt, 0], [0, H, 0], X, top_color, sections=48)))
    else:
        corner = rng.uniform(0.0, 0.25) * min(X, Z) + 0.005
        parts.append(("top", prism(rounded_rect(2 * X, 2 * Z, corner, n=5), H - tt, H, top_color, axis=1)))
    params = {"top": top, "base": base, "shelf": shelf, "half_length": X, "half_depth": Z,
              "height": H, "top_thickness": tt}
    under = H - tt + 0.25 * tt  # supports reach a little into the top

    shelf_y = H * rng.uniform(0.12, 0.3)
    shelf_t = max(tmin, tt * rng.uniform(0.6, 1.0))
    if base == "four_legs":
        t = max(tmin * 1.1, longest * rng.uniform(0.03, 0.055))
        taper = rng.uniform(0.55, 1.0)
        round_legs = bool(rng.random() < 0.4)
        inset = rng.uniform(0.0, 0.12) * min(X, Z)
        if top == "round":
            rr = X * 0.7 - inset
            corners = [(rr * np.cos(a), rr * np.sin(a)) for a in np.pi / 4 + np.pi / 2 * np.arange(4)]
        else:
            cx, cz = X - inset - t / 2 - 0.01, Z - inset - t / 2 - 0.01
            corners = [(cx, cz), (-cx, cz), (-cx, -cz), (cx, -cz)]
        for cx, cz in corners:
            parts.append(("base", post([cx, 0, cz], [cx, under, cz], t * taper, t, base_color, round_legs)))
        apron = bool(rng.random() < 0.5)
        if apron:
            ah = H * rng.uniform(0.08, 0.16)
            at = max(tmin, t * 0.5)
            (ax, az) = (abs(corners[0][0]), abs(corners[0][1]))
            for sz in (1, -1):
                parts.append(("base", box([0, under - ah / 2, sz * (az + t / 2 - at / 2)], [2 * ax, ah, at],
                                          base_color)))
            for sx in (1, -1):
                parts.append(("base", box([sx * (ax + t / 2 - at / 2), under - ah / 2, 0], [at, ah, 2 * az],
                                          base_color)))
        if shelf == "shelf":
            ax, az = abs(corners[0][0]), abs(corners[0][1])
            f = 1 - shelf_y / under * (1 - taper)  # legs are thinner lower down
            parts.append(("shelf", box([0, shelf_y, 0], [2 * ax + t * f * 0.8, shelf_t, 2 * az + t * f * 0.8],
                                       top_color)))
        params.update({"leg_thickness": t, "leg_taper": taper, "round_legs": round_legs, "apron": apron,
                       "leg_inset": inset})
    elif base == "pedestal":
        rc = max(tmin, longest * rng.uniform(0.025, 0.06))
        double = top == "rectangular" and X > 1.2 * Z and rng.random() < 0.7
        xs = [-X * 0.5, X * 0.5] if double else [0.0]
        foot = rng.uniform(0.45, 0.8) * min(X, Z) if not double else rng.uniform(0.6, 0.9) * Z
        foot_style = "disc" if rng.random() < 0.5 else "cross"
        ft = max(tmin, longest * rng.uniform(0.02, 0.04))
        for x in xs:
            parts.append(("base", cylinder([x, ft * 0.5, 0], [x, under, 0], rc, base_color, sections=24)))
            plate = min(rng.uniform(2.0, 4.0) * rc, 0.9 * min(X, Z))
            parts.append(("base", cylinder([x, under - ft, 0], [x, under, 0], plate, base_color, sections=24)))
            if foot_style == "disc":
                prof = [[0, 0], [foot, 0], [foot, ft * 0.6], [foot * 0.6, ft], [rc * 1.2, ft * 1.8],
                        [0, ft * 1.8]]
                disc = lathe(prof, base_color, sections=40)
                disc.apply_translation([x, 0, 0])
                parts.append(("base", disc))
            else:
                n_feet = 4 if not double else 2
                for k in range(n_feet):
                    a = np.pi / 4 + np.pi / 2 * k if not double else np.pi / 2 + np.pi * k
                    end = np.array([x + foot * np.cos(a), 0, foot * np.sin(a)])
                    parts.append(("base", cylinder([x, ft, 0], [end[0], ft * 0.6, end[2]], ft * 0.6,
                                                   base_color, sections=12)))
        if double:
            parts.append(("base", box([0, H * 0.45, 0], [X, max(tmin, rc), max(tmin, rc)], base_color)))
        params.update({"column_radius": rc, "pedestals": len(xs), "foot": foot_style, "foot_radius": foot})
    else:
        # Trestle and panel: a support at each end of the x axis.
        inset = rng.uniform(0.05, 0.2) * X
        xe = X - inset if top != "round" else X * rng.uniform(0.45, 0.65)
        zd = _half_depth_at(top, X, Z, xe) * rng.uniform(0.75, 0.95)
        if base == "trestle":
            pw = max(tmin, longest * rng.uniform(0.03, 0.05))    # thickness along x
            pd = rng.uniform(0.15, 0.4) * zd * 2                  # depth of the upright along z
            fh = max(tmin, longest * rng.uniform(0.03, 0.05))    # foot/rail height
            for sx in (1, -1):
                x = sx * xe
                parts.append(("base", box([x, under / 2, 0], [pw, under, pd], base_color)))
                parts.append(("base", box([x, fh / 2, 0], [pw * 1.6, fh, 2 * zd], base_color)))
                parts.append(("base", box([x, under - fh / 2, 0], [pw * 1.2, fh, 2 * zd * 0.9], base_color)))
            sh = max(tmin, longest * rng.uniform(0.03, 0.06))
            sy = H * rng.uniform(0.3, 0.55)
            parts.append(("base", box([0, sy, 0], [2 * xe, sh, max(tmin, pd * 0.4)], base_color)))
            params.update({"upright_thickness": pw, "upright_depth": pd})
        else:
            pw = max(tmin, longest * rng.uniform(0.03, 0.06))
            for sx in (1, -1):
                parts.append(("base", box([sx * xe, under / 2, 0], [pw, under, 2 * zd], base_color)))
            back_panel = bool(rng.random() < 0.4)
            if back_panel:
                bh = under * rng.uniform(0.3, 0.6)
                parts.append(("base", box([0, under - bh / 2, -zd * rng.uniform(0.5, 0.9)],
                                          [2 * xe, bh, pw * 0.8], base_color)))
            params.update({"panel_thickness": pw, "back_panel": back_panel})
        if shelf == "shelf":
            parts.append(("shelf", box([0, shelf_y, 0], [2 * xe, shelf_t, 2 * zd * 0.95], top_color)))
        params.update({"support_x": xe, "support_half_depth": zd})
    if shelf == "shelf":
        params["shelf_height"] = shelf_y
    mesh, ranges = assemble(parts)
    params["parts"] = ranges
    return turn_to_front(mesh), jsonable(params)
