"""The iMuJoCo variant catalog, the variant transforms (checked on the compiled MuJoCo models) and the
registered Gymnasium envs.

The expected values here are computed independently of ``fsbench.variants``: catalog counts from the
catalog file's text, geom masses and inertias from the capsule formulas, attachment points from the
model's joints and bodies. Every numpy array (and every option/visual/statistic field) of the compiled
variant model is compared with the base model; only the fields in ``DERIVED`` below may differ, and only
at the rows listed there.
"""

from __future__ import annotations

import functools
import json
import math
import re
import warnings
from collections import Counter
from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import fsbench
from fsbench.envs import base_gym_id, make_env
from fsbench.errors import FsbenchError, UnknownNameError
from fsbench.variants import (
    CATEGORIES,
    ENVS,
    GYM_BASE_IDS,
    KINDS,
    VariantSpec,
    all_variants,
    base_model,
    categories,
    describe,
    get_variant,
    list_variants,
    make_model,
    paper_listed_counts,
    parse_variant,
    part_to_mj_name,
    variant_xml,
    xml_path,
)

RTOL, ATOL = 1e-9, 1e-12
VARIANTS = all_variants()


def _ids(v: VariantSpec) -> str:
    return v.key


# --------------------------------------------------------------------------------------------------
# The catalog, parsed here with a plain split of the catalog file


def _raw_catalog() -> dict[str, list[str]]:
    text = (Path(fsbench.__file__).parent / "catalog" / "imujoco_variants.txt").read_text()
    out: dict[str, list[str]] = {}
    for line in text.splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        env, ids = line.split(":", 1)
        out[env.strip()] = [s.strip() for s in ids.split(",")]
    return out


RAW = _raw_catalog()
UNIQUE = {env: list(dict.fromkeys(ids)) for env, ids in RAW.items()}


def _category_of(vid: str) -> str:
    kind = vid.split("-")[0]
    return kind.removesuffix("inc").removesuffix("dec")


def test_catalog_has_153_unique_variants():
    assert len(VARIANTS) == 153
    assert len(set(VARIANTS)) == len({v.key for v in VARIANTS}) == len({v.gym_id for v in VARIANTS}) == 153
    assert {env: len(list_variants(env)) for env in ENVS} == {"Hopper": 36, "HalfCheetah": 53, "Walker2d": 64}
    assert {env: len(ids) for env, ids in UNIQUE.items()} == {"Hopper": 36, "HalfCheetah": 53, "Walker2d": 64}
    # The paper lists 37 Hopper variants (154 in all); the extra one is a repeat.
    assert paper_listed_counts() == {env: len(ids) for env, ids in RAW.items()} == {
        "Hopper": 37, "HalfCheetah": 53, "Walker2d": 64,
    }
    repeats = {env: [i for i, n in Counter(ids).items() if n > 1] for env, ids in RAW.items()}
    assert repeats == {"Hopper": ["jointdec-50-footjoint"], "HalfCheetah": [], "Walker2d": []}
    # The paper's order per env, first occurrence of the repeat kept.
    for env in ENVS:
        assert [v.id for v in list_variants(env)] == UNIQUE[env]
    assert [v.env for v in VARIANTS] == sorted((v.env for v in VARIANTS), key=ENVS.index)


def test_counts_per_env_and_category():
    expected = Counter((env, _category_of(vid)) for env, ids in UNIQUE.items() for vid in ids)
    assert expected[("HalfCheetah", "friction")] == 0
    assert expected[("Hopper", "friction")] == 4 and expected[("Walker2d", "friction")] == 8
    for env in ENVS:
        for cat in CATEGORIES:
            got = list_variants(env, cat)
            assert len(got) == expected[(env, cat)], (env, cat)
            assert all(v.env == env and v.category == cat for v in got)
        assert categories(env) == [c for c in CATEGORIES if expected[(env, c)]]
    for cat in CATEGORIES:
        assert len(list_variants(category=cat)) == sum(expected[(env, cat)] for env in ENVS)
    assert list_variants("HalfCheetah", "friction") == []
    assert categories("HalfCheetah") == ["mass", "joint", "length"]
    assert categories("Hopper") == categories("Walker2d") == list(CATEGORIES)


def test_spec_fields():
    for v in VARIANTS:
        assert v.kind in KINDS and re.fullmatch(r"[a-z]+-\d+-[a-z]+", v.id)
        assert v.category == _category_of(v.id) and v.direction in ("inc", "dec")
        assert v.factor == pytest.approx(1 + v.percent / 100 if v.direction == "inc" else 1 - v.percent / 100)
        assert v.factor > 0
        assert v.element == ("joint" if v.category == "joint" else "geom")
        assert v.key == f"{v.env}/{v.id}" and v.gym_id == f"fsbench/{v.env}-{v.id}-v0" and str(v) == v.key
        assert v.category != "joint" or v.direction == "dec"
        model = base_model(v.env)
        if v.element == "joint":
            j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, v.mj_name)
            assert j >= 0 and model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE and model.jnt_limited[j]
        else:
            g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, v.mj_name)
            assert g >= 0 and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE and model.geom_bodyid[g] > 0
        if v.category == "friction":
            assert "foot" in v.part


def test_part_names():
    assert part_to_mj_name("Hopper", "torsogeom", "geom") == "torso_geom"
    assert part_to_mj_name("Walker2d", "footleftgeom", "geom") == "foot_left_geom"
    assert part_to_mj_name("Walker2d", "thighleftjoint", "joint") == "thigh_left_joint"
    assert part_to_mj_name("HalfCheetah", "bshin", "joint") == "bshin"
    assert get_variant("HalfCheetah", "massinc-300-head").mj_name == "head"
    with pytest.raises(FsbenchError):
        part_to_mj_name("Hopper", "torso", "geom")


def test_id_round_trip():
    for v in VARIANTS:
        assert parse_variant(v.gym_id) == v
        assert parse_variant(v.key) == v
        assert parse_variant(f"{v.env}-{v.id}") == v
        assert parse_variant(f"  {v.key}\n") == v
        assert get_variant(v.env, v.id) == v
        d = v.to_dict()
        assert json.loads(json.dumps(d)) == d == {"env": v.env, "kind": v.kind, "percent": v.percent, "part": v.part}
        assert VariantSpec.from_dict(d) == v
        assert v.gym_id in gym.registry
    for env in ENVS:
        assert base_gym_id(env) in gym.registry


def test_unknown_env_error():
    with pytest.raises(UnknownNameError) as exc:
        list_variants("Hoper")
    msg = str(exc.value)
    assert "unknown env 'Hoper'" in msg and "Did you mean 'Hopper'?" in msg
    assert "Valid choices: HalfCheetah, Hopper, Walker2d." in msg
    assert isinstance(exc.value, FsbenchError) and isinstance(exc.value, KeyError)
    with pytest.raises(UnknownNameError, match="Did you mean 'Walker2d'"):
        get_variant("Walker2D", "massinc-300-torsogeom")


def test_unknown_variant_error():
    with pytest.raises(UnknownNameError) as exc:
        get_variant("Hopper", "massinc-200-torsogem")
    assert exc.value.suggestions[0] == "massinc-200-torsogeom"
    msg = str(exc.value)
    assert "unknown Hopper variant 'massinc-200-torsogem'" in msg and "'massinc-200-torsogeom'" in msg
    assert "fsbench variants list --env Hopper" in msg and "36 valid choices" in msg
    with pytest.raises(UnknownNameError) as exc:
        parse_variant("Hopper/massinc-200-torsogem")
    assert exc.value.suggestions[0] == "massinc-200-torsogeom"
    # An unknown env in a full id: suggestions in the spelling that was used.
    with pytest.raises(UnknownNameError) as exc:
        parse_variant("fsbench/Hoper-massinc-200-torsogeom-v0")
    assert exc.value.suggestions[0] == "fsbench/Hopper-massinc-200-torsogeom-v0"
    assert "153 valid choices" in str(exc.value)
    with pytest.raises(UnknownNameError) as exc:
        parse_variant("Hoper/massinc-200-torsogeom")
    assert exc.value.suggestions[0] == "Hopper/massinc-200-torsogeom"
    # HalfCheetah has no friction variants; "base" is not a variant.
    with pytest.raises(UnknownNameError, match="unknown HalfCheetah variant"):
        get_variant("HalfCheetah", "frictioninc-25-footgeom")
    with pytest.raises(UnknownNameError):
        parse_variant("fsbench/Hopper-base-v0")
    with pytest.raises(UnknownNameError):
        parse_variant("Hopper")
    with pytest.raises(UnknownNameError, match="massinc-200-torsogeom"):
        VariantSpec.from_dict({"env": "Hopper", "kind": "massinc", "percent": 250, "part": "torsogeom"})


def test_unknown_category_error():
    with pytest.raises(UnknownNameError) as exc:
        list_variants("Hopper", "frction")
    msg = str(exc.value)
    assert "Did you mean 'friction'?" in msg and "Valid choices: friction, joint, length, mass." in msg


# --------------------------------------------------------------------------------------------------
# Independent geometry: capsule volume and inertia, and the mass model of each base env


def _capsule_volume(r: float, h: float) -> float:
    """Cylinder of length 2h plus two hemispherical caps of radius r."""
    return math.pi * r * r * 2 * h + 4.0 / 3.0 * math.pi * r**3


def _capsule_inertia(density: float, r: float, h: float) -> np.ndarray:
    """Principal inertia of a capsule about its centre (axis z)."""
    length = 2 * h
    cyl = density * math.pi * r * r * length
    caps = density * 4.0 / 3.0 * math.pi * r**3
    perp = cyl * (3 * r * r + length * length) / 12 + caps * (2 * r * r / 5 + length * length / 4 + 3 * length * r / 8)
    axial = cyl * r * r / 2 + caps * 2 * r * r / 5
    return np.array([perp, perp, axial])


def _quat_mat(q: np.ndarray) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(q, dtype=float))
    return mat.reshape(3, 3)


def _geoms_of(model: Any, body: int) -> list[int]:
    return [g for g in range(model.ngeom) if model.geom_bodyid[g] == body]


@functools.cache
def _base_density(env: str) -> float:
    """Hopper and Walker2d: MuJoCo's (and Walker2d's default) 1000. HalfCheetah: ``settotalmass="14"``
    rescales the unscaled masses (density 1000), i.e. an effective density of 14 / total volume."""
    if env != "HalfCheetah":
        return 1000.0
    m = base_model(env)
    volume = sum(_capsule_volume(*m.geom_size[g][:2]) for g in range(m.ngeom) if m.geom_bodyid[g] > 0)
    return 14.0 / volume


def _expected_body(model: Any, body: int, density: dict[int, float]) -> tuple[float, np.ndarray, np.ndarray]:
    """Mass, centre of mass and inertia tensor (about the COM, body frame) of a body from its capsules."""
    mass, first, tensor = 0.0, np.zeros(3), np.zeros((3, 3))
    for g in _geoms_of(model, body):
        assert model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE
        r, h = (float(x) for x in model.geom_size[g][:2])
        m = density[g] * _capsule_volume(r, h)
        rot = _quat_mat(model.geom_quat[g])
        p = model.geom_pos[g]
        tensor += rot @ np.diag(_capsule_inertia(density[g], r, h)) @ rot.T + m * (p @ p * np.eye(3) - np.outer(p, p))
        mass += m
        first += m * p
    com = first / mass
    return mass, com, tensor - mass * (com @ com * np.eye(3) - np.outer(com, com))


def _assert_body_is(model: Any, body: int, expected: tuple[float, np.ndarray, np.ndarray]) -> None:
    mass, com, tensor = expected
    rot = _quat_mat(model.body_iquat[body])
    compiled = rot @ np.diag(model.body_inertia[body]) @ rot.T
    assert model.body_mass[body] == pytest.approx(mass, rel=RTOL)
    np.testing.assert_allclose(model.body_ipos[body], com, rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(compiled, tensor, rtol=RTOL, atol=RTOL * np.abs(tensor).max())


@pytest.mark.parametrize("env", ENVS)
def test_base_mass_model(env):
    """The independent mass model above reproduces every body of the base models."""
    m = base_model(env)
    density = {g: _base_density(env) for g in range(m.ngeom)}
    for body in range(1, m.nbody):
        _assert_body_is(m, body, _expected_body(m, body, density))
    if env == "HalfCheetah":
        assert float(np.sum(m.body_mass)) == pytest.approx(14.0, rel=RTOL)


# --------------------------------------------------------------------------------------------------
# The allow-list: what MuJoCo's compiler derives from the edited quantity, and at which rows
#
# Row scopes: "body" the edited body; "geom" the edited geom; "joint" the edited joint; "ancestors" the
# edited body and every body above it (world included); "ancestor_dofs" the dofs of those bodies (the
# diagonal of the mass matrix they span); "body_dofs" the dofs of the edited body; "body_bvh" the BVH
# nodes of the edited body (its bounding boxes are stored in its inertial frame); "com_frames" cameras and
# lights whose centre-of-mass reference (target body, else own body) is an ancestor of the edited body;
# "bodies" every body but the world; "all" every row (quantities of the whole inverse mass matrix).

_MASS_DERIVED = {
    "body_mass": "body",
    "body_inertia": "body",  # principal inertia
    "body_ipos": "body",  # COM moves when the body has other geoms (HalfCheetah's torso + head)
    "body_iquat": "body",  # principal axes rotate, same case
    "body_subtreemass": "ancestors",
    "dof_M0": "ancestor_dofs",  # diagonal of M at qpos0
    "dof_invweight0": "all",  # diagonal of M^-1: every dof
    "body_invweight0": "bodies",
    "actuator_acc0": "all",  # acceleration from unit actuator force, through M^-1
    "dof_length": "body_dofs",  # rotational dofs' length scale (sleep thresholds), from the body's extent about its COM
    "bvh_aabb": "body_bvh",  # geom boxes in the body's inertial frame (moves for multi-geom bodies)
    "cam_poscom0": "com_frames",  # trackcom camera offset from the subtree COM
    "light_poscom0": "com_frames",
}

DERIVED: dict[str, dict[str, str]] = {
    "mass": _MASS_DERIVED,
    "length": {
        **_MASS_DERIVED,
        "geom_size": "geom",
        "geom_pos": "geom",  # the capsule centre moves (attached end fixed)
        "geom_aabb": "geom",
        "geom_rbound": "geom",
        "geom_sameframe": "geom",  # the capsule centre may leave the body origin (torso)
        "body_sameframe": "body",  # ... and so may the body's inertial frame
    },
    "joint": {"jnt_range": "joint"},
    "friction": {"geom_friction": "geom"},
}
"""Per category: the MjModel arrays allowed to differ from the base model, and at which rows."""

STAT_DERIVED: dict[str, set[str]] = {
    "mass": {"stat.meanmass", "stat.meaninertia", "stat.meansize"},  # meansize: from body inertia boxes
    "length": {"stat.meanmass", "stat.meaninertia", "stat.meansize"},
    "joint": set(),
    "friction": set(),
}
"""Per category: the ``model.stat`` fields allowed to differ (``opt`` and ``vis`` never may)."""


def _edited(v: VariantSpec, model: Any) -> tuple[int, int, int]:
    """(joint or -1, geom or -1, body) the variant edits, looked up by name in the model."""
    if v.element == "joint":
        j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, v.mj_name)
        return j, -1, int(model.jnt_bodyid[j])
    g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, v.mj_name)
    return -1, g, int(model.geom_bodyid[g])


def _ancestors(model: Any, body: int) -> set[int]:
    out = {body}
    while body != 0:
        body = int(model.body_parentid[body])
        out.add(body)
    return out


def _allowed_rows(v: VariantSpec, model: Any) -> dict[str, set[int]]:
    j, g, b = _edited(v, model)
    anc = _ancestors(model, b)

    def com_frames(bodyid: np.ndarray, targetid: np.ndarray) -> set[int]:
        return {i for i in range(len(bodyid)) if (targetid[i] if targetid[i] >= 0 else bodyid[i]) in anc}

    scopes = {
        "body": {b},
        "geom": {g},
        "joint": {j},
        "ancestors": anc,
        "ancestor_dofs": {d for d in range(model.nv) if model.dof_bodyid[d] in anc},
        "body_dofs": {d for d in range(model.nv) if model.dof_bodyid[d] == b},
        "body_bvh": set(range(model.body_bvhadr[b], model.body_bvhadr[b] + model.body_bvhnum[b])),
        "bodies": set(range(1, model.nbody)),
        "all": None,
    }
    out: dict[str, set[int]] = {}
    for field, scope in DERIVED[v.category].items():
        if scope == "com_frames":
            rows = com_frames(model.cam_bodyid, model.cam_targetbodyid) if field.startswith("cam") else com_frames(
                model.light_bodyid, model.light_targetbodyid
            )
        else:
            rows = scopes[scope]
        out[field] = set(range(len(getattr(model, field)))) if rows is None else rows
    return out


def _model_arrays(model: Any) -> dict[str, np.ndarray]:
    return {n: getattr(model, n) for n in dir(model) if not n.startswith("_") and isinstance(getattr(model, n), np.ndarray)}


def _struct_fields(obj: Any, prefix: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name in dir(obj):
        if name.startswith("_"):
            continue
        value = getattr(obj, name)
        if callable(value):
            continue
        if type(value).__module__.startswith("mujoco"):
            out.update(_struct_fields(value, f"{prefix}{name}."))
        else:
            out[prefix + name] = value
    return out


def _model_scalars(model: Any) -> dict[str, Any]:
    """Sizes, names, paths, signature, and every field of ``opt``, ``vis`` and ``stat``."""
    out = {
        n: getattr(model, n) for n in dir(model)
        if not n.startswith("_") and n not in ("opt", "vis", "stat")
        and not isinstance(getattr(model, n), np.ndarray) and not callable(getattr(model, n))
    }
    for name in ("opt", "vis", "stat"):
        out.update(_struct_fields(getattr(model, name), name + "."))
    return out


def _differing_rows(new: np.ndarray, base: np.ndarray) -> set[int]:
    assert new.shape == base.shape and new.dtype == base.dtype
    if base.dtype.kind in "fc":
        same = np.isclose(new, base, rtol=RTOL, atol=ATOL, equal_nan=True)
    else:
        same = new == base
    if base.ndim == 0:
        return set() if bool(same) else {0}
    if base.size == 0:
        return set()
    return set(np.flatnonzero(~same.reshape(len(base), -1).all(axis=1)).tolist())


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (bytes, str)):
        return a == b
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype.kind in "fc":
        return a.shape == b.shape and bool(np.allclose(a, b, rtol=RTOL, atol=ATOL, equal_nan=True))
    return a.shape == b.shape and bool(np.array_equal(a, b))


@functools.cache
def _diff(v: VariantSpec) -> tuple[dict[str, set[int]], set[str]]:
    """Rows that differ per MjModel array, and the scalar/struct fields that differ."""
    base, new = base_model(v.env), make_model(v)
    a, b = _model_arrays(base), _model_arrays(new)
    assert a.keys() == b.keys() and len(a) > 400
    rows = {k: r for k in a if (r := _differing_rows(b[k], a[k]))}
    sa, sb = _model_scalars(base), _model_scalars(new)
    assert sa.keys() == sb.keys()
    return rows, {k for k in sa if not _same(sb[k], sa[k])}


# --------------------------------------------------------------------------------------------------
# Each variant, compiled


def _check_mass(v: VariantSpec, base: Any, new: Any) -> None:
    _, g, b = _edited(v, base)
    d0, f = _base_density(v.env), v.factor
    geom_mass = d0 * _capsule_volume(*base.geom_size[g][:2])
    single = _geoms_of(base, b) == [g]
    if single:
        assert base.body_mass[b] == pytest.approx(geom_mass, rel=RTOL)
    assert new.body_mass[b] - base.body_mass[b] == pytest.approx((f - 1) * geom_mass, rel=RTOL)
    _assert_body_is(new, b, _expected_body(new, b, {gg: d0 * (f if gg == g else 1.0) for gg in range(new.ngeom)}))
    if single:  # same shape, f x density: inertia x f, same frame
        np.testing.assert_allclose(new.body_inertia[b], f * base.body_inertia[b], rtol=RTOL)
        np.testing.assert_allclose(new.body_ipos[b], base.body_ipos[b], rtol=RTOL, atol=ATOL)
        np.testing.assert_allclose(new.body_iquat[b], base.body_iquat[b], rtol=RTOL, atol=ATOL)


def _capsule_ends(model: Any, g: int) -> tuple[np.ndarray, np.ndarray]:
    axis = _quat_mat(model.geom_quat[g])[:, 2]
    half = float(model.geom_size[g][1])
    return model.geom_pos[g] - half * axis, model.geom_pos[g] + half * axis


def _check_length(v: VariantSpec, base: Any, new: Any) -> None:
    _, g, b = _edited(v, base)
    f = v.factor
    assert new.geom_size[g][0] == base.geom_size[g][0] and new.geom_size[g][2] == base.geom_size[g][2]
    assert new.geom_size[g][1] == pytest.approx(f * base.geom_size[g][1], rel=RTOL)
    # Which end is attached: the one nearest the body's (limited) hinge, else nearest a child body.
    ends = _capsule_ends(base, g)
    hinges = [j for j in range(base.njnt) if base.jnt_bodyid[j] == b and base.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE
              and base.jnt_limited[j]]
    children = [c for c in range(1, base.nbody) if base.body_parentid[c] == b]
    if hinges:
        dist = [float(np.linalg.norm(e - base.jnt_pos[hinges[0]])) for e in ends]
    else:
        assert b == 1 and children  # a geom of the root body
        dist = [min(float(np.linalg.norm(e - base.body_pos[c])) for c in children) for e in ends]
    assert not math.isclose(dist[0], dist[1])
    fixed, free = (ends[0], ends[1]) if dist[0] < dist[1] else (ends[1], ends[0])
    new_ends = _capsule_ends(new, g)
    k = int(np.argmin([np.linalg.norm(e - fixed) for e in new_ends]))
    np.testing.assert_allclose(new_ends[k], fixed, rtol=0, atol=ATOL)
    np.testing.assert_allclose(new_ends[1 - k], fixed + f * (free - fixed), rtol=0, atol=1e-11)
    for c in children:  # nothing hangs off the free end
        assert np.linalg.norm(base.body_pos[c] - fixed) < np.linalg.norm(base.body_pos[c] - free)
    # Same density: mass and inertia follow the new volume.
    d0 = _base_density(v.env)
    dvol = _capsule_volume(*new.geom_size[g][:2]) - _capsule_volume(*base.geom_size[g][:2])
    assert new.body_mass[b] - base.body_mass[b] == pytest.approx(d0 * dvol, rel=RTOL)
    _assert_body_is(new, b, _expected_body(new, b, {gg: d0 for gg in range(new.ngeom)}))


def _check_joint(v: VariantSpec, base: Any, new: Any) -> None:
    j, _, _ = _edited(v, base)
    f = v.factor
    (lo, hi), (lo1, hi1) = base.jnt_range[j], new.jnt_range[j]
    assert hi1 - lo1 == pytest.approx(f * (hi - lo), rel=RTOL)
    assert lo <= lo1 <= 0.0 <= hi1 <= hi
    assert lo1 == pytest.approx(f * lo, rel=RTOL, abs=ATOL) and hi1 == pytest.approx(f * hi, rel=RTOL, abs=ATOL)
    assert new.jnt_limited[j] and new.qpos0[new.jnt_qposadr[j]] == 0.0


def _check_friction(v: VariantSpec, base: Any, new: Any) -> None:
    _, g, _ = _edited(v, base)
    assert new.geom_friction[g][0] == pytest.approx(v.factor * base.geom_friction[g][0], rel=RTOL)
    np.testing.assert_array_equal(new.geom_friction[g][1:], base.geom_friction[g][1:])


_CHECKS = {"mass": _check_mass, "length": _check_length, "joint": _check_joint, "friction": _check_friction}


@pytest.mark.parametrize("v", VARIANTS, ids=_ids)
def test_compiled_variant(v):
    """The variant changes its part exactly as specified, and nothing else but what the compiler derives."""
    base, new = base_model(v.env), make_model(v)
    _CHECKS[v.category](v, base, new)
    rows, scalars = _diff(v)
    allowed = _allowed_rows(v, base)
    unexpected = {k: sorted(r - allowed.get(k, set())) for k, r in rows.items() if r - allowed.get(k, set())}
    assert not unexpected, f"fields changed outside the allow-list (field: rows): {unexpected}"
    assert scalars <= STAT_DERIVED[v.category], f"unexpected changes: {sorted(scalars - STAT_DERIVED[v.category])}"
    # The changes in the changed quantity itself are there (and tex_data, names... are covered above).
    primary = {"mass": "body_mass", "length": "geom_size", "joint": "jnt_range", "friction": "geom_friction"}
    assert primary[v.category] in rows


def test_allow_list_is_tight():
    """Every allow-list entry is needed: it differs in some variant of its category."""
    for cat in CATEGORIES:
        specs = list_variants(category=cat)
        seen_arrays = set().union(*(_diff(v)[0].keys() for v in specs))
        seen_stat = set().union(*(_diff(v)[1] for v in specs))
        assert seen_arrays == set(DERIVED[cat]), cat
        assert seen_stat == STAT_DERIVED[cat], cat


def test_changes_touch_all_ancestors():
    """Row scopes are exact for the basic derived fields: e.g. every ancestor's subtree mass changes."""
    for v in list_variants(category="mass") + list_variants(category="length"):
        rows, _ = _diff(v)
        _, g, b = _edited(v, base_model(v.env))
        assert rows["body_mass"] == {b} and rows["body_inertia"] == {b}
        assert rows["body_subtreemass"] == _ancestors(base_model(v.env), b)
        if v.category == "length":
            assert rows["geom_size"] == rows["geom_pos"] == {g}
    for v in list_variants(category="joint") + list_variants(category="friction"):
        rows, scalars = _diff(v)
        j, g, _ = _edited(v, base_model(v.env))
        assert rows == ({"jnt_range": {j}} if v.category == "joint" else {"geom_friction": {g}}) and not scalars


def test_variant_xml_text():
    for v in VARIANTS:
        text = variant_xml(v)
        assert text.startswith(f"<!-- fsbench variant {v.key} ")
        assert variant_xml.__wrapped__(v) == text  # deterministic, not just cached
        if v.env == "HalfCheetah":
            assert "settotalmass" not in text
    assert "settotalmass" in fsbench.variants.base_xml("HalfCheetah")


def test_xml_path(tmp_path, monkeypatch):
    monkeypatch.setenv("FSBENCH_HOME", str(tmp_path))
    v = get_variant("Walker2d", "lengthinc-200-footgeom")
    path = xml_path(v)
    assert path.parent == tmp_path / "xml" and path.read_text() == variant_xml(v)
    assert xml_path(v) == path and sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == [path.name]
    assert xml_path("Walker2d").name == "walker2d_v5.xml"


def test_describe():
    changes = describe(get_variant("HalfCheetah", "massinc-300-head"))
    assert [c.quantity for c in changes] == ["geom head mass", "body torso mass"]
    assert changes[0].base[0] == pytest.approx(1.58745, abs=5e-6) and changes[0].new[0] == pytest.approx(6.34979, abs=5e-6)
    assert str(changes[1]) == "body torso mass: 6.25021 kg -> 11.0126 kg"
    (rng, width) = describe(get_variant("Hopper", "jointdec-50-footjoint"))
    assert rng.base == pytest.approx((-45.0, 45.0)) and rng.new == pytest.approx((-22.5, 22.5))
    assert width.new[0] == pytest.approx(45.0)
    (friction,) = describe(get_variant("Walker2d", "frictiondec-25-footleftgeom"))
    assert friction.base[0] == pytest.approx(1.9) and friction.new[0] == pytest.approx(1.425)


# --------------------------------------------------------------------------------------------------
# Gymnasium envs

_CHECKED_FIELDS = ("body_mass", "body_inertia", "body_ipos", "geom_size", "geom_pos", "geom_friction", "jnt_range")


@pytest.mark.parametrize("gym_id", [v.gym_id for v in VARIANTS] + [base_gym_id(e) for e in ENVS])
def test_check_env(gym_id):
    spec = None if gym_id.endswith("-base-v0") else parse_variant(gym_id)
    env_name = gym_id.split("/")[1].split("-")[0]
    env = gym.make(gym_id)
    base = gym.make(GYM_BASE_IDS[env_name])
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            warnings.filterwarnings("ignore", message=r".*A Box observation space (minimum|maximum) value is")
            check_env(env.unwrapped, skip_render_check=True)
        assert env.spec.max_episode_steps == base.spec.max_episode_steps == 1000
        assert env.observation_space == base.observation_space and env.action_space == base.action_space
        expected = base_model(env_name) if spec is None else make_model(spec)
        for field in _CHECKED_FIELDS:
            np.testing.assert_array_equal(getattr(env.unwrapped.model, field), getattr(expected, field), err_msg=field)
        # Variants change the dynamics, not the initial-state distribution.
        np.testing.assert_array_equal(env.reset(seed=7)[0], base.reset(seed=7)[0])
    finally:
        env.close()
        base.close()


@pytest.mark.parametrize("env_name", ENVS)
def test_base_env_matches_gymnasium(env_name):
    ours, theirs = gym.make(base_gym_id(env_name)), gym.make(GYM_BASE_IDS[env_name])
    try:
        a, b = ours.reset(seed=123), theirs.reset(seed=123)
        np.testing.assert_array_equal(a[0], b[0])
        rng = np.random.default_rng(0)
        space = theirs.action_space
        for _ in range(10):
            action = rng.uniform(space.low, space.high).astype(space.dtype)
            a, b = ours.step(action), theirs.step(action)
            np.testing.assert_array_equal(a[0], b[0])
            assert a[1:4] == b[1:4] and a[4].keys() == b[4].keys()
    finally:
        ours.close()
        theirs.close()


def test_variant_env_differs_from_base():
    v = get_variant("Hopper", "massinc-300-torsogeom")
    ours, theirs = make_env("Hopper", v), gym.make("Hopper-v5")
    try:
        np.testing.assert_array_equal(ours.reset(seed=0)[0], theirs.reset(seed=0)[0])
        action = np.full(3, 0.5, dtype=np.float32)
        for _ in range(5):
            a, b = ours.step(action)[0], theirs.step(action)[0]
        assert not np.allclose(a, b)
    finally:
        ours.close()
        theirs.close()


def test_async_vector_env_spawn(tmp_path, monkeypatch):
    """Workers started with spawn build their variant env (and XML file) on their own.

    A fresh process needs ``import fsbench`` to know the ``fsbench/`` ids: with Gymnasium's
    ``"fsbench:<id>"`` spelling (or fsbench's own ``make_env``) the worker imports it.
    """
    monkeypatch.setenv("FSBENCH_HOME", str(tmp_path))  # inherited by the workers; empty here
    a = get_variant("Hopper", "massinc-200-torsogeom")
    b = get_variant("Hopper", "lengthinc-150-footgeom")
    fns = [lambda: gym.make(f"fsbench:{a.gym_id}"), functools.partial(make_env, b.env, b)]
    venv = gym.vector.AsyncVectorEnv(fns, context="spawn")
    try:
        obs, _ = venv.reset(seed=0)
        written = sorted(p.name.rsplit("-", 1)[0] for p in (tmp_path / "xml").glob("*.xml"))
        assert written == sorted([f"Hopper-{a.id}", f"Hopper-{b.id}"])
        actions = np.stack([np.full(3, 0.3, dtype=np.float32), np.full(3, -0.3, dtype=np.float32)])
        step_obs, rewards, terminated, truncated, _ = venv.step(actions)
    finally:
        venv.close()
    for i, v in enumerate((a, b)):  # the workers simulated exactly the variant
        local = make_env(v.env, v)
        try:
            np.testing.assert_allclose(obs[i], local.reset(seed=i)[0], rtol=0, atol=0)
            o, r, term, trunc, _ = local.step(actions[i])
            np.testing.assert_allclose(step_obs[i], o, rtol=0, atol=0)
            assert rewards[i] == pytest.approx(r, rel=1e-12)
            assert (terminated[i], truncated[i]) == (term, trunc) == (False, False)
        finally:
            local.close()
