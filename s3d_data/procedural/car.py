"""Procedural cars.

The fifth category is a car rather than a bottle: a bottle is rotationally
symmetric about its axis, so its azimuth is undefined and every pose number
measured on it would be meaningless; a car has a clear front and back (hood,
windshield, head- and tail-lights) and only a left/right mirror symmetry,
which keeps the viewpoint defined over the full circle while still being a
near-symmetric case.

Styles: sedan (three boxes: hood, cabin, trunk), hatchback (short, the cabin
reaching the rear), SUV/van (tall, upright, big wheels, high clearance) and
pickup (cab plus an open bed).  Length, width, height, wheel size, overhangs,
windshield and rear-window rake vary continuously within a style.

Canonical frame (CONVENTIONS): y up, the wheels standing on y = 0 (the
lowest points of the car), front (headlights) towards -z, the car
mirror-symmetric in x.  (The recipe builds it facing +z and turns it,
:func:`geometry.turn_to_front`.)  Parts are closed and overlap (the wheels
reach into the body, the cabin sits in it), so the car is one connected
solid.
"""

from __future__ import annotations

import numpy as np

from .geometry import assemble, box, cylinder, jitter_color, jsonable, pick, prism, turn_to_front

BODY_STYLES = ("sedan", "hatchback", "suv", "pickup")

_PAINT = np.array([[0.80, 0.10, 0.10], [0.10, 0.22, 0.55], [0.92, 0.92, 0.92], [0.12, 0.12, 0.13],
                   [0.60, 0.62, 0.65], [0.15, 0.45, 0.25], [0.95, 0.75, 0.15], [0.45, 0.30, 0.20]])
_GLASS = np.array([0.22, 0.28, 0.35])
_TYRE = np.array([0.08, 0.08, 0.09])
_RIM = np.array([0.72, 0.73, 0.75])
_HEAD = np.array([0.98, 0.96, 0.82])
_TAIL = np.array([0.85, 0.08, 0.08])
_TRIM = np.array([0.18, 0.18, 0.19])

# Per style: length, height, wheel radius, clearance, windshield rake and
# rear rake (degrees from horizontal), relative hood length.
_RANGES = {
    "sedan": dict(L=(4.2, 5.2), H=(1.22, 1.5), rw=(0.30, 0.35), clear=(0.14, 0.2),
                  ws=(28, 38), rear=(36, 50), hood=(0.22, 0.28), belt=(0.5, 0.58), nose=(0.55, 0.75)),
    "hatchback": dict(L=(3.1, 4.3), H=(1.4, 1.62), rw=(0.29, 0.34), clear=(0.14, 0.2),
                      ws=(26, 38), rear=(50, 75), hood=(0.2, 0.26), belt=(0.5, 0.6), nose=(0.55, 0.75)),
    "suv": dict(L=(4.2, 5.2), H=(1.65, 2.15), rw=(0.36, 0.43), clear=(0.22, 0.32),
                ws=(30, 50), rear=(72, 86), hood=(0.12, 0.24), belt=(0.5, 0.58), nose=(0.7, 0.88)),
    "pickup": dict(L=(5.0, 6.0), H=(1.72, 2.0), rw=(0.37, 0.44), clear=(0.24, 0.34),
                   ws=(38, 55), rear=(82, 89), hood=(0.19, 0.25), belt=(0.52, 0.58), nose=(0.75, 0.9)),
}


def _u(rng, lo_hi):
    return float(rng.uniform(*lo_hi))


def generate(rng: np.random.Generator):
    """One car from ``rng``: (mesh, params).

    params holds the style (``body``), the proportions and ``parts``: role
    -> [first_face, stop_face) for body, cabin, wheels, headlights,
    taillights.
    """
    style = pick(rng, BODY_STYLES)
    g = _RANGES[style]
    van = style == "suv" and bool(rng.random() < 0.35)
    if van:  # a van: taller, a short sloping nose, the cabin over the front wheels
        g = dict(g, H=(1.9, 2.35), hood=(0.07, 0.14), ws=(35, 55), belt=(0.4, 0.5), clear=(0.16, 0.24),
                 rw=(0.32, 0.38), nose=(0.5, 0.7))
    L, H, rw, clear = _u(rng, g["L"]), _u(rng, g["H"]), _u(rng, g["rw"]), _u(rng, g["clear"])
    W = rng.uniform(1.65, 2.05) * (1.0 if style != "hatchback" else rng.uniform(0.9, 1.0))
    tmin = L / 40.0
    zf, zr = L / 2, -L / 2
    belt = clear + (H - clear) * _u(rng, g["belt"])       # top of the lower body
    nose = clear + (belt - clear) * _u(rng, g["nose"])  # top of the front face
    hood_len = L * _u(rng, g["hood"])
    ws_base = zf - hood_len                                  # windshield base (z)
    rear_drop = (belt - clear) * rng.uniform(0.1, 0.3)
    chamfer = (belt - clear) * rng.uniform(0.15, 0.35)

    # Lower body: side profile (z, y), convex, extruded across the width.
    lower = np.array([
        [zr + chamfer, clear], [zf - chamfer, clear], [zf, clear + chamfer], [zf, nose],
        [zf - 0.35 * (nose - clear) - 0.1, nose + 0.6 * (belt - nose)], [ws_base, belt],
        [zr + 0.12, belt], [zr, belt - rear_drop], [zr, clear + chamfer * 0.7],
    ])
    paint_color = jitter_color(rng, _PAINT[rng.integers(len(_PAINT))], 0.05)
    parts = [("body", prism(lower, -W / 2, W / 2, paint_color, axis=0))]

    # Cabin (glass-coloured) with a body-coloured roof slab.
    roof_h = H
    cab_bottom = belt - 0.08
    rise = roof_h - belt
    ws = np.radians(_u(rng, g["ws"]))
    rear_rake = np.radians(_u(rng, g["rear"]))
    roof_front = ws_base - rise / np.tan(ws)
    if style == "sedan":
        cab_rear = zr + L * rng.uniform(0.16, 0.22)
    elif style == "pickup":
        cab_rear = ws_base - L * rng.uniform(0.3, 0.42)
    else:
        cab_rear = zr + L * rng.uniform(0.0, 0.03) + 0.05
    roof_rear = cab_rear + rise / np.tan(rear_rake)
    if roof_rear > roof_front - 0.4:  # keep a roof at least 40 cm long
        shift = roof_rear - (roof_front - 0.4)
        roof_rear -= shift
        cab_rear = roof_rear - rise / np.tan(rear_rake)
    Wc = W * rng.uniform(0.84, 0.95)
    cabin = np.array([[cab_rear, cab_bottom], [ws_base + 0.02, cab_bottom], [ws_base, belt],
                      [roof_front, roof_h], [roof_rear, roof_h], [cab_rear, belt]])
    glass = jitter_color(rng, _GLASS, 0.04)
    parts.append(("cabin", prism(cabin, -Wc / 2, Wc / 2, glass, axis=0)))
    roof_t = max(tmin, 0.06 * rise + 0.05)
    roof = np.array([[roof_rear - 0.04, roof_h - roof_t], [roof_front + 0.04, roof_h - roof_t],
                     [roof_front - 0.03, roof_h + 0.03], [roof_rear + 0.03, roof_h + 0.03]])
    parts.append(("cabin", prism(roof, -Wc / 2 - 0.02, Wc / 2 + 0.02, paint_color, axis=0)))
    # A B-pillar in body colour splits the side glass (not on a pickup's short cab).
    pw = max(tmin, 0.12)
    if style != "pickup" and roof_front - roof_rear > 3 * pw:
        zb = cab_rear + (ws_base - cab_rear) * rng.uniform(0.45, 0.6)
        zb = float(np.clip(zb, roof_rear + pw, roof_front - pw))
        parts.append(("cabin", box([0, (cab_bottom + roof_h) / 2, zb],
                                   [Wc + 0.03, roof_h - cab_bottom, pw], paint_color)))
    params = {"body": style, "van": van, "length": L, "width": W, "height": H, "wheel_radius": rw,
              "clearance": clear, "beltline": belt, "hood_length": hood_len,
              "windshield_deg": float(np.degrees(ws)), "rear_deg": float(np.degrees(rear_rake)),
              "cabin_rear": cab_rear}

    if style == "pickup":
        wt = tmin * rng.uniform(1.0, 1.3)
        bed_h = (H - belt) * rng.uniform(0.3, 0.5)
        z0, z1 = zr, cab_rear + 0.05
        for sx in (1, -1):
            parts.append(("body", box([sx * (W / 2 - wt / 2), belt + bed_h / 2 - 0.03, (z0 + z1) / 2],
                                      [wt, bed_h + 0.06, z1 - z0], paint_color)))
        parts.append(("body", box([0, belt + bed_h / 2 - 0.03, zr + wt / 2], [W, bed_h + 0.06, wt],
                                  paint_color)))
        # A dark bed floor shows the open bed.
        parts.append(("body", box([0, belt, (z0 + z1) / 2], [W - 2 * wt + 0.02, 0.06, z1 - z0 - wt],
                                  jitter_color(rng, _TRIM, 0.03))))
        params["bed_height"] = bed_h
    if style == "suv" and rng.random() < 0.4:
        # Spare wheel on the tailgate.
        ys = (clear + belt) / 2 + 0.1
        parts.append(("wheels", cylinder([0, ys, zr + 0.05], [0, ys, zr - 0.22], rw * 0.85, _TYRE, 32)))
        params["spare_wheel"] = True

    # Wheels: axis along x, touching y = 0, the outer face just outside the body.
    front_oh = L * rng.uniform(0.16, 0.22) if style != "hatchback" else L * rng.uniform(0.15, 0.19)
    rear_oh = L * rng.uniform(0.18, 0.26) if style != "hatchback" else L * rng.uniform(0.13, 0.18)
    ww = rng.uniform(0.18, 0.3)
    tyre = jitter_color(rng, _TYRE, 0.02)
    rim = jitter_color(rng, _RIM, 0.06)
    rim_r = rw * rng.uniform(0.5, 0.68)
    for z in (zf - front_oh, zr + rear_oh):
        for sx in (1, -1):
            x_out = sx * (W / 2 + 0.02)
            x_in = sx * (W / 2 + 0.02 - ww)
            parts.append(("wheels", cylinder([x_in, rw, z], [x_out, rw, z], rw, tyre, 32)))
            parts.append(("wheels", cylinder([x_out - sx * 0.05, rw, z], [x_out + sx * 0.015, rw, z],
                                             rim_r, rim, 24)))
    params.update({"wheelbase": L - front_oh - rear_oh, "wheel_width": ww})

    # Lights: headlights on the front face, taillights on the rear.
    lw = W * rng.uniform(0.14, 0.22)
    lh = (nose - clear) * rng.uniform(0.2, 0.35)
    ly = nose - lh / 2 - 0.04
    tly = belt - rear_drop - lh / 2 - 0.05
    for sx in (1, -1):
        lx = sx * (W / 2 - lw / 2 - 0.06)
        parts.append(("headlights", box([lx, ly, zf], [lw, lh, 0.08], _HEAD)))
        parts.append(("taillights", box([lx, tly, zr], [lw * 0.8, lh, 0.08], _TAIL)))
    # Bumpers: dark strips across the width, front and back.
    bh = (nose - clear) * rng.uniform(0.2, 0.35)
    trim = jitter_color(rng, _TRIM, 0.03)
    depth = 0.4 * chamfer + 0.08  # reaches back into the chamfered corner
    by = clear + chamfer * 0.6 + bh / 2
    parts.append(("body", box([0, by, zf + 0.05 - depth / 2], [W * 0.96, bh, depth], trim)))
    parts.append(("body", box([0, by, zr - 0.05 + depth / 2], [W * 0.96, bh, depth], trim)))
    mesh, ranges = assemble(parts)
    params["parts"] = ranges
    return turn_to_front(mesh), jsonable(params)
