"""Membership rules measured on the shared rigs: which vertices should measure a part?

Run from the project root::

    python bench/bench_membership.py     # writes the membership section of BENCHMARKS.md

Every rig is fitted with its default profile choice (``--profile auto``), every part switched
to one candidate rule, all with the seed's other steps (top-4 pruning, the median of
point-to-segment distances; ``FitOptions`` defaults), at the fitting stage alone (no end-part
or flat-part shaping, so that only membership differs). Candidates:

- ``seed``: the seed tool's rule (a kept influence on the head or the tail bone), counted as
  the seed counts;
- ``dominant``: the strongest kept influence is the head or a bone between head and tail;
- ``(a) tail inside``: a kept influence on the head (or a bone between), or on the tail where
  the vertex projects inside the segment (``0 <= t <= 1`` along head -> tail);
- ``(a) + 10 %``: the same with ``-0.1 <= t <= 1.1``;
- ``(b) strongest``: the strongest kept influence is the head or the tail;
- ``(a)+(b)``: the strongest kept influence is the head (or a bone between), or the tail where
  the vertex projects inside the segment;
- ``segment``: ``(a)+(b)`` with ties within 1e-4 of the strongest counting for every tied bone
  and the fallbacks (kept influences below ``min_vertices`` members, the seed's members when
  empty) -- capfit's implementation (:mod:`worker.core.fitting`), the default.

Measured per rig (:func:`worker.core.qa.evaluate.evaluate` at bind pose): parts fitted; parts left
empty that the seed fills; parts that fell back; share of capsules with at most 35 % of their
volume outside the mesh (voxel estimate); the union of the capsules over the mesh volume; the
largest left/right radius asymmetry over mirrored pairs, next to the mesh's own (the largest
left/right difference of the limb thickness at mid-segment, by rays cast from the segment to
the mesh surface); thigh radius over the true thigh thickness (the same ray-cast figure).
"""

from __future__ import annotations

import statistics
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import SHARED_RIGS, machine, table, update_section  # noqa: E402

from worker.core import fitting as F  # noqa: E402
from worker.core.influences import keep_strongest  # noqa: E402
from worker.core.qa.evaluate import evaluate  # noqa: E402
from worker.core.rig import Rig, triangles  # noqa: E402
from worker.core.synthetic import make_humanoid  # noqa: E402
from worker.pipeline.fit import FitRequest, resolve_parts  # noqa: E402
from worker.pipeline.load import load_normalized  # noqa: E402

RIGS = ["mixamo_ybot.fbx", "mixamo_Michelle.glb", "mannequiny.glb",
        "quaternius_AnimatedHuman.fbx", "Fox.glb", "ufbx_maya_kenney_character_7700_binary.fbx",
        "CesiumMan.glb", "AnimLabSimpleMale.fbx", "quaternius_Stegosaurus.fbx"]
CANDIDATES = ["seed", "dominant", "(a) tail inside", "(a) + 10 %", "(b) strongest", "(a)+(b)",
              "segment"]
IMPLEMENTED: dict[str, F.Membership] = {"seed": "seed", "dominant": "dominant",
                                        "segment": "segment"}
"""Candidates fitted by :func:`worker.core.fitting.fit_rig` itself."""


def _rigs() -> list[tuple[str, Rig]]:
    out = [("synthetic humanoid", make_humanoid().rig)]
    for name in RIGS:
        path = SHARED_RIGS / name
        if path.exists():
            out.append((name, load_normalized(path)))
    return out


def _members(rule: str, spec: F.PartSpec, kept_i: np.ndarray, kept_w: np.ndarray,
             strongest: np.ndarray, points: np.ndarray, bind: np.ndarray,
             parents: np.ndarray) -> np.ndarray:
    """Member vertex ids of one part under one of the candidates not in the fitter."""
    start, end = F._segment_ends(spec, bind)
    axis = end - start
    length2 = float(axis @ axis)
    t = (points - start) @ axis / length2 if length2 > 0 else np.full(len(points), np.nan)
    live = kept_w > 0

    def kept(j: int) -> np.ndarray:
        return ((kept_i == j) & live).any(axis=1)

    own_joints = F._dominant_joints_of(spec, parents)  # head, bones between, extra joints
    has_tail = spec.tail != spec.head
    if rule.startswith("(a)") and "(b)" not in rule:
        margin = 0.1 if "10 %" in rule else 0.0
        sel = np.zeros(len(points), dtype=bool)
        for j in own_joints:
            sel |= kept(j)
        if has_tail:
            sel |= kept(spec.tail) & (t >= -margin) & (t <= 1 + margin)
    elif rule == "(b) strongest":
        sel = np.isin(strongest, [spec.head, spec.tail, *spec.extra_joints])
    elif rule == "(a)+(b)":
        sel = np.isin(strongest, own_joints)
        if has_tail:
            sel |= (strongest == spec.tail) & (t >= 0) & (t <= 1)
    else:
        raise ValueError(rule)
    return np.flatnonzero(sel)


def fit_candidate(rule: str, rig: Rig, parts: list[F.PartSpec]
                  ) -> tuple[list[F.CapsuleFit], list[str]]:
    """Fits of every part under ``rule``, and the parts that fell back (``segment``)."""
    opts = F.FitOptions(keep_members=True)
    if rule in IMPLEMENTED:
        fits, _ = F.fit_rig(rig, [replace(p, membership=IMPLEMENTED[rule]) for p in parts], opts)
        fell = [f.part for f in fits if any(i.code == "FIT_MEMBERSHIP_FALLBACK" for i in f.issues)]
        return fits, fell
    points, idx, wts = F.rig_influences(rig, fitting=True)
    kept_i, kept_w = keep_strongest(idx, wts, opts.max_influences, False)
    strongest, _ = F.dominant_joints(kept_i, kept_w)
    bind = np.asarray(rig.skeleton.bind_world, dtype=np.float64)
    parents = np.asarray(rig.skeleton.parents)
    extent = float(np.linalg.norm(np.ptp(bind[:, :3, 3], axis=0)))
    fits = []
    for spec in parts:
        members = _members(rule, spec, kept_i, kept_w, strongest, points, bind, parents)
        if len(members) == 0:
            continue
        plan = F._plan(spec, [members.astype(np.int64)], len(members), bind, extent)
        dist = F.member_distances(points, plan.members, plan.start, plan.end)
        fit = F._finish(plan, dist, points, F.orthonormal_frame(bind[spec.head]), opts)
        if fit.radius > 0:
            fits.append(fit)
    return fits, []


def thickness(rig: Rig, spec: F.PartSpec, rays: int = 24) -> float:
    """Median distance from the segment's midpoint to the mesh surface, along ``rays``
    directions perpendicular to it (nearest hit each; NaN when fewer than half hit)."""
    points = rig.bind_points()
    tris, offset = [], 0
    for mesh in rig.meshes:
        tris.append(triangles(mesh) + offset)
        offset += mesh.vertex_count
    corners = points[np.concatenate(tris)]
    bind = np.asarray(rig.skeleton.bind_world, dtype=np.float64)
    start, end = F._segment_ends(spec, bind)
    length = float(np.linalg.norm(end - start))
    if length == 0:
        return float("nan")
    axis = (end - start) / length
    origin = (start + end) / 2
    u = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    to_origin = origin - corners[:, 0]
    q = np.cross(to_origin, e1)
    hit_t = np.einsum("ij,ij->i", e2, q)
    hits = []
    for angle in np.linspace(0, 2 * np.pi, rays, endpoint=False):
        d = np.cos(angle) * u + np.sin(angle) * v
        p = np.cross(d, e2)  # Moller-Trumbore
        det = np.einsum("ij,ij->i", e1, p)
        ok = np.abs(det) > 1e-30
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        a = np.einsum("ij,ij->i", to_origin, p) * inv
        b = (q @ d) * inv
        dist = hit_t * inv
        good = ok & (a >= 0) & (b >= 0) & (a + b <= 1) & (dist > 0)
        if good.any():
            hits.append(float(dist[good].min()))
    return float(np.median(hits)) if len(hits) >= rays // 2 else float("nan")


def _is_thigh(rig: Rig, spec: F.PartSpec) -> bool:
    name = rig.skeleton.names[spec.head].lower()
    return ("upleg" in name or "thigh" in name) and spec.tail != spec.head


def measure(name: str, rig: Rig) -> list[dict[str, object]]:
    parts, info, _ = resolve_parts(rig, FitRequest(Path(name), Path("/nonexistent")))
    by_name = {p.name: p for p in parts}
    truth = {p.name: thickness(rig, p) for p in parts if _is_thigh(rig, p)}
    seed_parts: set[str] = set()
    mesh_asym: float | None = None
    rows = []
    for rule in CANDIDATES:
        fits, fell = fit_candidate(rule, rig, parts)
        result = evaluate(rig, fits, animations=[])
        if rule == "seed":
            seed_parts = {f.part for f in fits}
            pairs = [(by_name[s.left], by_name[s.right]) for s in result.symmetry]
            own = [abs(thickness(rig, a) / thickness(rig, b) - 1) for a, b in pairs
                   if a.head != a.tail and b.head != b.tail]
            own = [x for x in own if np.isfinite(x)]
            mesh_asym = max(own) if own else None
        outside = [p.outside_mesh for p in result.parts if p.outside_mesh is not None]
        radii = {f.part: f.radius for f in fits}
        rows.append({
            "rig": name, "profile": info.name, "rule": rule, "fits": len(fits),
            "parts": len(parts),
            "emptied": sorted(seed_parts - set(radii)),
            "fell": fell,
            "ok35": sum(o <= 0.35 for o in outside) / len(outside) if outside else float("nan"),
            "outside_median": statistics.median(outside) if outside else float("nan"),
            "ratio": result.volume.ratio if result.volume else float("nan"),
            "asym": max((abs(s.radius_ratio - 1) for s in result.symmetry), default=0.0),
            "mesh_asym": mesh_asym,
            "thigh": [radii[p] / truth[p] for p in truth if p in radii and np.isfinite(truth[p])],
        })
    return rows


def _pct(x: float | None) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.0%}"


def _range(values: list[float]) -> str:
    if not values:
        return "-"
    lo, hi = min(values), max(values)
    return f"{lo:.2f}" if abs(hi - lo) < 0.005 else f"{lo:.2f}–{hi:.2f}"


def full_table(rows: list[dict]) -> str:
    headers = ["rig (profile)", "rule", "parts fitted", "emptied vs seed", "fell back",
               "capsules ≤ 35 % outside", "outside (median)", "union / mesh",
               "L/R asymmetry (max)", "mesh's own L/R", "thigh r / true"]
    out, last = [], None
    for r in rows:
        first = r["rig"] != last
        last = r["rig"]
        out.append([f"{r['rig']} ({r['profile']})" if first else "", r["rule"],
                    f"{r['fits']}/{r['parts']}", ", ".join(r["emptied"]) or "0",
                    str(len(r["fell"])), _pct(r["ok35"]), _pct(r["outside_median"]),
                    f"{r['ratio']:.2f}", f"{r['asym']:.1%}",
                    f"{r['mesh_asym']:.1%}" if r["mesh_asym"] is not None else "-",
                    _range(r["thigh"])])
    return table(headers, out)


def summary_table(rows: list[dict]) -> str:
    headers = ["rule", "parts emptied that the seed fills", "capsules ≤ 35 % outside (all rigs)",
               "union / mesh", "worst L/R asymmetry", "thigh r / true thigh"]
    out = []
    for rule in CANDIDATES:
        mine = [r for r in rows if r["rule"] == rule]
        emptied = sum(len(r["emptied"]) for r in mine)
        where = sorted({_short(r["rig"]) for r in mine if r["emptied"]})
        ok = [r["ok35"] * r["fits"] for r in mine if np.isfinite(r["ok35"])]
        total = sum(r["fits"] for r in mine if np.isfinite(r["ok35"]))
        worst = max(mine, key=lambda r: r["asym"])
        out.append([f"**{rule}**" if rule == "segment" else rule,
                    f"{emptied}" + (f" ({', '.join(where)})" if where else ""),
                    f"{sum(ok) / total:.0%}" if total else "-",
                    _range([r["ratio"] for r in mine]),
                    f"{worst['asym']:.1%} ({_short(worst['rig'])})",
                    _range([x for r in mine for x in r["thigh"]])])
    return table(headers, out)


def _short(rig: str) -> str:
    stem = rig.split(".")[0]
    for noise in ("mixamo_", "quaternius_", "ufbx_maya_", "_character_7700_binary"):
        stem = stem.replace(noise, "")
    return stem


def seed_compatibility() -> str:
    """The seed's own sheet layout on Y Bot with ``membership seed``, through ``fit_asset``,
    against the literal port of the seed's loop (``bench/seed_port.py``)."""
    import tempfile

    import seed_port

    from worker.pipeline.fit import fit_asset

    path = SHARED_RIGS / "mixamo_ybot.fbx"
    if not path.exists():
        return ""
    rows = [line for line in (ROOT / "profiles" / "mixamo.csv").read_text().splitlines()
            if line and not line.startswith("#")][1:]
    with tempfile.TemporaryDirectory() as tmp:
        sheet = Path(tmp) / "seed_sheet.csv"
        sheet.write_text("Part Name,HeadBone,TailBone,,Type:,Humanoid\n" + "\n".join(rows)
                         + "\n0,0,0\n")
        result = fit_asset(FitRequest(path, Path(tmp) / "out", profile=str(sheet),
                                      membership="seed", previews=False))
    rig = result.rig
    parts = [(cells[0], cells[1], cells[2]) for cells in (r.split(",") for r in rows)]
    port = seed_port.fit(seed_port.prepare(rig), parts)
    positions = dict(zip(rig.skeleton.names, rig.skeleton.bind_positions(), strict=True))
    worst_r, worst_h = (0.0, ""), (0.0, "")
    for c in result.report.colliders:
        _, head, tail = next(p for p in parts if p[0] == c.part)
        radius, _ = port[c.part]
        assert radius is not None, c.part
        dr = abs(c.radius / radius - 1)
        dh = abs(c.height / float(np.linalg.norm(positions[tail] - positions[head])) - 1)
        worst_r = max(worst_r, (dr, c.part))
        worst_h = max(worst_h, (dh, c.part))
    return (f"Seed compatibility: the Mixamo sheet in the seed's export layout on "
            f"mixamo_ybot.fbx with `--membership seed` ({len(result.report.colliders)} parts, "
            f"through `fit_asset`) against `bench/seed_port.py`: worst radius deviation "
            f"{worst_r[0]:.2e} ({worst_r[1]}), worst length deviation {worst_h[0]:.2e} "
            f"({worst_h[1]}); the limit is 3 % (`tests/test_membership.py`).\n")


def main() -> None:
    np.seterr(all="ignore")
    compat = seed_compatibility()
    rows = [row for name, rig in _rigs() for row in measure(name, rig)]
    summary = summary_table(rows)
    body = (f"## Membership rules\n\n`bench/bench_membership.py` on {machine()}: every rig "
            "with its default profile choice, every part switched to one rule, the seed's "
            "other steps (top-4 pruning, median distance), fitting stage only; QA at bind "
            "pose. Candidates and figures: the script's docstring. The mesh's own L/R figure "
            "is the largest left/right difference of the limb thickness measured on the mesh "
            "(rays from the segment's midpoint), the floor for the capsules' asymmetry.\n\n"
            "Over all rigs:\n\n" + summary + "\n\n" + compat + "\nPer rig:\n\n"
            + full_table(rows) + "\n")
    print(body)
    update_section("membership", body)


if __name__ == "__main__":
    main()
