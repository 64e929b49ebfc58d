"""Procedural airplanes.

Styles: straight, swept or delta wings; no engines, engines in pods under the
wings (one or two per side) or pods on the rear fuselage; a conventional tail
(stabiliser on the fuselage) or a T-tail (stabiliser on top of the fin).
Fuselage length and radius, wingspan, chord, taper, sweep, dihedral, wing
height and position vary continuously within a style.

Canonical frame (CONVENTIONS): fuselage along z with the nose towards -z
(the front), wings spanning x, y up (the fin points up); the airplane is
mirror-symmetric in x.  (The recipe builds it nose to +z and turns it,
:func:`geometry.turn_to_front`.)  Every part is closed and parts overlap
(the wing passes through the fuselage, the fin's root is inside it, pylons
reach into wing and pod), so the airplane is one connected solid.
"""

from __future__ import annotations

import numpy as np

from .geometry import (airfoil, assemble, box, ellipse, jitter_color, jsonable, loft, pick,
                       turn_to_front)

WING_STYLES = ("straight", "swept", "delta")
ENGINE_STYLES = ("none", "under_wing", "rear")
TAIL_STYLES = ("conventional", "t_tail")

_LIVERY = np.array([[0.93, 0.93, 0.94], [0.80, 0.80, 0.82], [0.55, 0.58, 0.62], [0.20, 0.28, 0.55],
                    [0.75, 0.15, 0.15], [0.35, 0.42, 0.30], [0.95, 0.80, 0.25]])
_ACCENT = np.array([[0.75, 0.12, 0.12], [0.12, 0.25, 0.60], [0.95, 0.65, 0.10], [0.15, 0.15, 0.18],
                    [0.20, 0.55, 0.35], [0.93, 0.93, 0.94]])
_GREY = np.array([[0.45, 0.46, 0.48], [0.62, 0.63, 0.65], [0.30, 0.30, 0.32]])


def _color(rng, palette, spread=0.05):
    return jitter_color(rng, palette[rng.integers(len(palette))], spread)


def _surface(stations, n, tmin, plane):
    """Rings of a lifting surface.

    stations: list of (s, le, chord, offset): position along the span axis,
    leading-edge z, chord, offset along the thickness axis.
    plane: "xy" for a wing (span x, thickness y) or "yx" for a fin (span y,
    thickness x).
    """
    rings = []
    for s, le, chord, off in stations:
        foil = airfoil(n, chord, max(0.12 * chord, tmin))
        ring = np.zeros((len(foil), 3))
        ring[:, 2] = le + foil[:, 0]
        if plane == "xy":
            ring[:, 0], ring[:, 1] = s, off + foil[:, 1]
        else:
            ring[:, 1], ring[:, 0] = s, off + foil[:, 1]
        rings.append(ring)
    return rings


def _wing(half_span, root_le, root_chord, tip_chord, sweep, dihedral, y0, tmin, color, n=14):
    """Both halves of a wing in one closed part: left tip, root (x = 0), right tip."""
    def station(x):
        f = abs(x) / half_span
        return (x, root_le - abs(x) * np.tan(sweep), root_chord + (tip_chord - root_chord) * f,
                y0 + abs(x) * np.tan(dihedral))
    return loft(_surface([station(-half_span), station(0.0), station(half_span)], n, tmin, "xy"), color)


def _fuselage(L, r, aspect, nose, tail, upsweep, tail_r, color, sides=20):
    """Closed fuselage: rings of (possibly elliptic) cross-section along z,
    an ogive nose ending in a point at z = L/2, a tapered, upswept tail cone
    ending in a small cap at z = -L/2.  Returns (part, radius(z), centre_y(z))."""
    def radius(z):
        z = np.asarray(z, dtype=np.float64)
        out = np.full_like(z, r)
        zn = L / 2 - nose
        t = np.clip((z - zn) / nose, 0, 1)
        out = np.where(z > zn, r * np.sqrt(np.maximum(1 - t ** 2, 0)) ** 0.9, out)
        zt = -L / 2 + tail
        t = np.clip((zt - z) / tail, 0, 1)
        out = np.where(z < zt, r + (tail_r - r) * t ** 1.3, out)
        return out

    def center(z):
        z = np.asarray(z, dtype=np.float64)
        zt = -L / 2 + tail
        t = np.clip((zt - z) / tail, 0, 1)
        return upsweep * r * t ** 1.5

    # From the end of the cylindrical part up to just short of the tip point.
    zs_nose = L / 2 - nose * (1 - np.cos(np.linspace(0, np.pi / 2, 8)))[::-1][:-1]
    zs = np.concatenate([np.linspace(-L / 2, L / 2 - nose, 14)[:-1], zs_nose])
    unit = ellipse(sides, 1.0, aspect)
    rings = []
    for z in zs:
        ring = np.zeros((sides, 3))
        rz = float(radius(z))
        ring[:, 0] = rz * unit[:, 0]
        ring[:, 1] = float(center(z)) + rz * unit[:, 1]
        ring[:, 2] = z
        rings.append(ring)
    rings.append(np.array([[0.0, float(center(L / 2)), L / 2]]))
    return loft(rings, color), radius, center


def _nacelle(center, radius, length, color, sides=16):
    """Closed engine pod along z, intake towards +z."""
    cx, cy, cz = center
    prof = [(0.5, 0.88), (0.45, 1.0), (0.1, 1.0), (-0.35, 0.92), (-0.5, 0.6)]
    unit = ellipse(sides, 1.0, 1.0)
    rings = []
    for f, s in prof:
        ring = np.zeros((sides, 3))
        ring[:, 0] = cx + radius * s * unit[:, 0]
        ring[:, 1] = cy + radius * s * unit[:, 1]
        ring[:, 2] = cz + f * length
        rings.append(ring)
    return loft(rings, color)


# Ranges of the trapezoid planforms, drawn in this order: sweep (deg), root
# chord (x L), tip chord (x root chord), span (x L), root leading edge (x L).
_PLANFORMS = {
    "straight": ((0.0, 8.0), (0.11, 0.2), (0.45, 1.0), (0.8, 1.4), (0.02, 0.15)),
    "swept": ((22.0, 40.0), (0.15, 0.26), (0.2, 0.45), (0.7, 1.25), (0.05, 0.2)),
}


def generate(rng: np.random.Generator):
    """One airplane from ``rng``: (mesh, params).

    params holds the styles (``wing``, ``engines``, ``tail``), the
    proportions (``fuselage_length``, ``wingspan``, ...) and ``parts``:
    role -> [first_face, stop_face) for fuselage, wings, tail, engines.
    """
    wing_style = pick(rng, WING_STYLES)
    engines = pick(rng, ENGINE_STYLES, (0.3, 0.45, 0.25))
    tail_style = pick(rng, TAIL_STYLES, (0.2, 0.8) if engines == "rear" else (0.65, 0.35))

    L = 1.0
    r = L * rng.uniform(0.04, 0.075)
    aspect = rng.uniform(1.0, 1.25)
    nose = L * rng.uniform(0.07, 0.18)
    tail = L * rng.uniform(0.2, 0.35)
    upsweep = rng.uniform(0.2, 0.8)
    tail_r = r * rng.uniform(0.2, 0.45)

    if wing_style in _PLANFORMS:
        sweep_deg, root, tip, span_l, le = _PLANFORMS[wing_style]
        sweep = np.radians(rng.uniform(*sweep_deg))
        root_chord = L * rng.uniform(*root)
        tip_chord = root_chord * rng.uniform(*tip)
        span = L * rng.uniform(*span_l)
        root_le = L * rng.uniform(*le)
    else:
        sweep = np.radians(rng.uniform(40.0, 60.0))
        root_chord = L * rng.uniform(0.42, 0.62)
        tip_chord = max(0.06 * L, root_chord * rng.uniform(0.04, 0.15))
        te_sweep = np.radians(rng.uniform(-8.0, 8.0))
        # Trailing edge almost straight: half-span from the chord loss.
        half = (root_chord - tip_chord) / (np.tan(sweep) - np.tan(te_sweep))
        span = 2 * half
        root_le = -L / 2 + tail * rng.uniform(0.1, 0.5) + root_chord
    half_span = span / 2
    dihedral = np.radians(rng.uniform(-3.0, 7.0))
    wing_y = r * rng.uniform(-0.6, 0.55)
    # Lifting surfaces at least ~1.25 voxel cells thick (32 per longest side),
    # so silhouettes of wing and tail match their voxels.
    tmin = max(L, span) * 1.25 / 32.0

    body_color = _color(rng, _LIVERY)
    # Wings always differ from the fuselage (a darker shade at least).
    wing_color = body_color * 0.82 if rng.random() < 0.4 else _color(rng, _GREY)
    tail_color = body_color if rng.random() < 0.35 else _color(rng, _ACCENT)
    engine_color = _color(rng, _GREY)

    fuselage, radius_at, center_at = _fuselage(L, r, aspect, nose, tail, upsweep, tail_r, body_color)
    parts = [("fuselage", fuselage)]
    wing = _wing(half_span, root_le, root_chord, tip_chord, sweep, dihedral, wing_y, tmin, wing_color)
    parts.append(("wings", wing))

    # Tail: a fin on top of the tail cone, a stabiliser on the fuselage or on the fin.
    fin_h = L * rng.uniform(0.1, 0.2)
    fin_root = L * rng.uniform(0.12, 0.2)
    fin_tip = fin_root * (rng.uniform(0.6, 0.85) if tail_style == "t_tail" else rng.uniform(0.35, 0.75))
    fin_sweep = np.radians(rng.uniform(20.0, 50.0))
    fin_le = -L / 2 + fin_root + L * rng.uniform(0.0, 0.04)
    z_mid = fin_le - fin_root / 2
    y_root = float(center_at(z_mid))
    y_tip = y_root + float(radius_at(z_mid)) * aspect + fin_h
    fin_tip_le = fin_le - (y_tip - y_root) * np.tan(fin_sweep)
    fin = loft(_surface([(y_root, fin_le, fin_root, 0.0), (y_tip, fin_tip_le, fin_tip, 0.0)], 12, tmin,
                        "yx"), tail_color)
    parts.append(("tail", fin))
    stab_half = min(L * rng.uniform(0.12, 0.22), 0.6 * half_span)
    stab_sweep = np.radians(rng.uniform(0.0, 10.0) if wing_style == "straight" else rng.uniform(20.0, 40.0))
    stab_dihedral = np.radians(rng.uniform(0.0, 8.0))
    if tail_style == "t_tail":
        stab_chord = fin_tip * rng.uniform(0.8, 1.0)
        stab_le, stab_y = fin_tip_le, y_tip - 0.5 * max(0.12 * stab_chord, tmin)
    else:
        stab_chord = L * rng.uniform(0.07, 0.13)
        stab_le = -L / 2 + stab_chord + L * rng.uniform(0.0, 0.04)
        stab_y = float(center_at(stab_le - stab_chord / 2)) + r * rng.uniform(-0.2, 0.2)
    stab = _wing(stab_half, stab_le, stab_chord, stab_chord * rng.uniform(0.4, 0.8), stab_sweep,
                 stab_dihedral, stab_y, tmin, tail_color, n=10)
    parts.append(("tail", stab))

    params = {"wing": wing_style, "engines": engines, "tail": tail_style, "fuselage_length": L,
              "fuselage_radius": r, "wingspan": span, "root_chord": root_chord,
              "tip_chord": tip_chord, "sweep_deg": float(np.degrees(sweep)),
              "dihedral_deg": float(np.degrees(dihedral)), "wing_height": wing_y,
              "fin_height": fin_h, "stabiliser_span": 2 * stab_half}

    if engines == "under_wing":
        per_side = int(rng.choice([1, 1, 2]))
        rn = L * rng.uniform(0.022, 0.042)
        ln = L * rng.uniform(0.12, 0.2)
        fracs = [rng.uniform(0.28, 0.42)] if per_side == 1 else [rng.uniform(0.25, 0.35),
                                                                  rng.uniform(0.55, 0.7)]
        for f in fracs:
            xw = max(f * half_span, r + rn * 1.4)
            le = root_le - xw * np.tan(sweep)
            chord = root_chord + (tip_chord - root_chord) * xw / half_span
            yw = wing_y + xw * np.tan(dihedral)
            drop = rn + max(0.12 * chord, tmin) / 2 + rng.uniform(0.0, 0.6) * rn
            zc = le + ln * rng.uniform(0.05, 0.35)
            for sx in (1.0, -1.0):
                parts.append(("engines", _nacelle((sx * xw, yw - drop, zc), rn, ln, engine_color)))
                py_lo, py_hi = yw - drop + rn * 0.5, yw
                plen = min(ln * 0.6, chord * 0.8)
                parts.append(("engines", box([sx * xw, (py_lo + py_hi) / 2, min(zc, le - plen / 2)],
                                             [tmin, py_hi - py_lo, plen], wing_color)))
        params.update({"engines_per_side": per_side, "engine_radius": rn, "engine_length": ln})
    elif engines == "rear":
        rn = L * rng.uniform(0.025, 0.042)
        ln = L * rng.uniform(0.13, 0.2)
        zc = -L / 2 + tail + rng.uniform(-0.05, 0.1) * L
        rf = float(radius_at(zc))
        gap = rn * rng.uniform(0.3, 0.8)
        xn = rf + gap + rn
        yc = float(center_at(zc)) + rf * rng.uniform(0.0, 0.5)
        for sx in (1.0, -1.0):
            parts.append(("engines", _nacelle((sx * xn, yc, zc), rn, ln, engine_color)))
            parts.append(("engines", box([sx * xn / 2, yc, zc], [xn, max(tmin, rn * 0.4), ln * 0.5],
                                         body_color)))
        params.update({"engines_per_side": 1, "engine_radius": rn, "engine_length": ln})
    else:
        params["engines_per_side"] = 0

    mesh, ranges = assemble(parts)
    params["parts"] = ranges
    return turn_to_front(mesh), jsonable(params)
