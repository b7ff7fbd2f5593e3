"""A corrected geometric model written for robot software: a URDF, or a DH table in the TOML robot format.

Data in, text out: the nominal chain, the corrected one (the parametric stage's ``robot_``, same class) and
the names of the frames to add. The corrected chain predicts ``T_c(q) = B_c prod_i [F_i J_i(q_i + o_i)] E_c``
in the measurements' frame (:class:`~diffeocal.robots.urdf.URDFChain`, :class:`~diffeocal.robots.dh.DHChain`),
with ``B_c = S B_0``: ``S`` the identified sensor-from-base motion, ``B_0`` the nominal base. The URDF keeps
the robot's ``base_link`` where the nominal model has it and adds

* a fixed joint ``base_link -> <sensor_link>`` at ``S^-1``: the measurements' (sensor's) frame, in which the
  corrected model's predictions are expressed (``S = I`` where no sensor frame was identified);
* a fixed joint ``<tip link> -> <tool_link>`` at the corrected measured point (and, for full poses, the
  measured frame's corrected orientation), so that ``T(sensor_link -> tool_link)(q) = T_c(q)``.

URDF chains: each moving joint's ``<origin>`` becomes ``P_i^-1 F_i J_i(o_i)``, ``P_i`` the fixed joints of the
file between the previous moving joint and this one (they stay as they are); a zero offset ``o_i`` folds into
the origin because a rotation about (or a translation along) the joint's axis commutes with the joint's own
motion: ``F J(o) J(q) = F J(q + o)``. Given the robot's URDF text, only those origins change and the frames
above are appended: meshes, other branches, limits and comments stay. Without it a bare URDF of the chain is
written (links without geometry). DH chains: the rows as in :func:`~diffeocal.robots.urdf.write_urdf`.

The DH table (:func:`dh_toml`) holds the corrected rows, tool and tool_rpy, and ``base = B_c``: read back with
``diffeocal calibrate --robot corrected.toml`` it predicts what the parametric stage predicts, in the
measurements' frame.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from diffeocal.core.so3 import np_rpy_from_matrix, np_xyz_rpy_matrix
from diffeocal.robots.coupled import couplings, inner
from diffeocal.robots.dh import DHChain
from diffeocal.robots.reading import MAX_LENGTH_M, MAX_URDF_BYTES, RobotSpecError, decode_utf8, read_robot_bytes
from diffeocal.robots.urdf import (
    URDFChain,
    URDFChainError,
    _check_urdf_xml,
    _fmt,
    _origin,
    _parse_xml,
    add_mimics,
    dh_urdf_tree,
    fixed_joint,
    load_urdf,
)

SENSOR_LINK = "measurement_frame"
TOOL_LINK = "measured_point"


class ExportError(ValueError):
    """A model, a robot file or a frame name that cannot be exported as asked."""


UNPHYSICAL = ("; the measurements determine this parameter poorly (an ill-conditioned direction, such as "
              "offsets along parallel joint axes that cancel out), so the corrected geometry is not physical even "
              "though its predictions are right: identify fewer parameters (--params) or measure more postures")


def _check_lengths(frames, names) -> None:
    """Refuse joint origins farther than the robot readers accept (``MAX_LENGTH_M``) from the previous joint."""
    for F, name in zip(frames, names):
        d = float(np.linalg.norm(np.asarray(F)[:3, 3]))
        if d > MAX_LENGTH_M:
            raise ExportError(f"the corrected joint {name} is {d:g} m from the previous joint, more than "
                              f"{MAX_LENGTH_M:g} m" + UNPHYSICAL)


def _rot(axis, angle: float) -> np.ndarray:
    """Rotation ``(3, 3)`` by ``angle`` about the unit ``axis`` (Rodrigues)."""
    u = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


def _joint_motion(kind: str, axis, value: float) -> np.ndarray:
    """``J(value)`` (4x4): rotation about ``axis`` (revolute, continuous) or translation along it (prismatic)."""
    T = np.eye(4)
    u = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    if kind == "prismatic":
        T[:3, 3] = value * u
    else:
        T[:3, :3] = _rot(u, value)
    return T


def _frames(chain) -> list[np.ndarray]:
    """``F_i J_i(o_i)`` per moving joint of a URDF chain (4x4)."""
    return [np_xyz_rpy_matrix(x, r) @ _joint_motion(t, a, float(o)) for x, r, t, a, o in zip(
        np.asarray(chain.origin_xyz), np.asarray(chain.origin_rpy), chain.joint_types, np.asarray(chain.axes),
        np.asarray(chain.offsets))]


def sensor_from_base(nominal, corrected) -> np.ndarray:
    """``S = B_c B_0^-1`` (4x4)."""
    return np.asarray(corrected.base, dtype=float) @ np.linalg.inv(np.asarray(nominal.base, dtype=float))


def _check_names(existing: set[str], *names: str) -> None:
    for n in names:
        if not n or any(c.isspace() for c in n):
            raise ExportError(f"frame name {n!r} must be non-empty and without spaces")
        if n in existing:
            raise ExportError(f"the URDF already has a link named {n!r}; choose another name for the added frame")
    if len(set(names)) != len(names):
        raise ExportError(f"the added frames need distinct names, got {', '.join(names)}")


def _tool_origin(tip_nominal: np.ndarray, corrected) -> np.ndarray:
    """Origin of ``tip link -> tool link``: ``E_0^-1 Trans(tip_xyz_c) Rot(tip_rpy_c) Trans(tool_c)``, ``E_0`` the
    nominal tip transform (what the file's fixed joints give), so the tool link lands where ``T_c`` puts it."""
    E = np_xyz_rpy_matrix(np.asarray(corrected.tip_xyz), np.asarray(corrected.tip_rpy))
    E[:3, 3] = E[:3, 3] + E[:3, :3] @ np.asarray(corrected.tool, dtype=float)
    return np.linalg.inv(tip_nominal) @ E


def urdf_text(nominal, corrected, *, source: str | Path | None = None, sensor_link: str = SENSOR_LINK,
              tool_link: str = TOOL_LINK, name: str = "robot_calibrated") -> str:
    """The corrected chain as URDF text (module docstring). ``nominal`` and ``corrected``: two
    :class:`URDFChain` (``source``: the robot's URDF file, whose chain must be ``nominal``) or two
    :class:`DHChain` (joint limits ``+-2 pi``; ``source`` must be None)."""
    coupling = couplings(nominal)
    nominal, corrected = inner(nominal), inner(corrected)
    if isinstance(nominal, DHChain) and isinstance(corrected, DHChain):
        if source is not None:
            raise ExportError("a DH robot has no URDF file to correct: leave out the source (export's --robot); "
                              "the URDF is written from the DH table")
        import dataclasses

        S = sensor_from_base(nominal, corrected)
        # The rows with the nominal base (base_link stays where the nominal model has it), tool added below.
        rows = dataclasses.replace(corrected, base=nominal.base, tool=np.zeros(3), tool_rpy=np.zeros(3))
        dh_toml(corrected)  # the same checks as the table: a geometry the robot readers accept
        root, last = dh_urdf_tree(rows, name=name)
        _add_mimics(root, [f"joint_{i}" for i in range(1, nominal.n_joints + 1)], coupling)
        _check_names({"base_link", "flange"} | {f"link_{i}" for i in range(1, nominal.n_joints + 1)},
                     sensor_link, tool_link)
        fixed_joint(root, last, tool_link, np_xyz_rpy_matrix(np.asarray(corrected.tool),
                                                             np.asarray(corrected.tool_rpy)))
        fixed_joint(root, "base_link", sensor_link, np.linalg.inv(S))
        ET.indent(root)
        return '<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n"
    if not (isinstance(nominal, URDFChain) and isinstance(corrected, URDFChain)):
        raise ExportError(f"URDF export needs a URDF or DH robot, not {type(nominal).__name__}")
    _check_lengths(_frames(corrected), corrected.joint_names)
    if source is None:
        return _bare_urdf(nominal, corrected, sensor_link, tool_link, name, coupling)
    return _edit_urdf(Path(source), nominal, corrected, sensor_link, tool_link, coupling)


def _add_mimics(root, names: list[str], coupling: list[dict | None]) -> None:
    try:
        add_mimics(root, names, coupling)
    except ValueError as e:
        raise ExportError(f"{e} (use --format dh)") from None


def _bare_urdf(nominal: URDFChain, corrected: URDFChain, sensor_link: str, tool_link: str, name: str,
               coupling: list[dict | None]) -> str:
    """A URDF of the chain alone: ``base_link``, one link per moving joint (the last is the tip link), the
    nominal base folded into the first origin, the coupled joints' ``<mimic>``, and the added frames."""
    names = [nominal.base_link] + [f"{j}_link" for j in nominal.joint_names[:-1]] + [nominal.tip_link]
    _check_names(set(names), sensor_link, tool_link)
    root = ET.Element("robot", name=name)
    for lk in names:
        ET.SubElement(root, "link", name=lk)
    B0 = np.asarray(nominal.base, dtype=float)
    for i, (F, jn, t, ax, (lo, hi)) in enumerate(zip(_frames(corrected), nominal.joint_names, nominal.joint_types,
                                                     np.asarray(nominal.axes), nominal.limits)):
        j = ET.SubElement(root, "joint", name=jn, type=t)
        ET.SubElement(j, "parent", link=names[i])
        ET.SubElement(j, "child", link=names[i + 1])
        _origin(j, B0 @ F if i == 0 else F)
        ET.SubElement(j, "axis", xyz=_fmt(ax))
        if t != "continuous":
            ET.SubElement(j, "limit", lower=repr(lo if math.isfinite(lo) else -2 * math.pi),
                          upper=repr(hi if math.isfinite(hi) else 2 * math.pi), effort="0", velocity="0")
    _add_mimics(root, list(nominal.joint_names), coupling)
    fixed_joint(root, nominal.tip_link, tool_link, _tool_origin(np.eye(4), corrected))
    fixed_joint(root, nominal.base_link, sensor_link, np.linalg.inv(sensor_from_base(nominal, corrected)))
    ET.indent(root)
    return '<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def _matrix(el) -> np.ndarray:
    """A ``<joint>``'s ``<origin>`` as 4x4 (identity where absent)."""
    o = el.find("origin")
    if o is None:
        return np.eye(4)
    xyz = [float(v) for v in o.get("xyz", "0 0 0").split()]
    rpy = [float(v) for v in o.get("rpy", "0 0 0").split()]
    return np_xyz_rpy_matrix(xyz, rpy)


def _edit_urdf(path: Path, nominal: URDFChain, corrected: URDFChain, sensor_link: str, tool_link: str,
               coupling: list[dict | None]) -> str:
    """The robot's own URDF with the chain's moving joints' origins corrected and the frames appended (its
    ``<mimic>`` elements stay: the coupling must be the model's)."""

    chain = load_urdf(path, tip=nominal.tip_link, base_link=nominal.base_link)
    if not (couplings(chain) == coupling and _same_chain(inner(chain), nominal) and _at_origin(nominal)):
        raise ExportError(f"{path}: its chain {nominal.base_link} -> {nominal.tip_link} is not the model's nominal "
                          f"robot (joints, couplings, origins, axes or base differ); give the URDF the model was "
                          f"calibrated with")
    root, by_child = _urdf_elements(path, sensor_link, tool_link)
    # The file's joints from the base to the tip: the fixed ones before each moving joint fold into its origin.
    frames, k, pending = _frames(corrected), 0, np.eye(4)
    for j in _path_joints(by_child, nominal.tip_link, nominal.base_link):
        if j.get("type") == "fixed":
            pending = pending @ _matrix(j)
            continue
        _set_origin(j, np.linalg.inv(pending) @ frames[k])
        k, pending = k + 1, np.eye(4)
    return _with_fixed_links(root, [(nominal.tip_link, tool_link, _tool_origin(pending, corrected)),
                                    (nominal.base_link, sensor_link, np.linalg.inv(sensor_from_base(nominal,
                                                                                                    corrected)))])


def _path_joints(by_child: dict, tip: str, base_link: str) -> list:
    """The file's ``<joint>`` elements from ``base_link`` down to ``tip``."""
    path, link = [], tip
    while link != base_link:
        j = by_child[link]
        path.append(j)
        link = j.find("parent").get("link")
    return path[::-1]


def _set_origin(joint, T: np.ndarray) -> None:
    """Set ``joint``'s ``<origin>`` to the 4x4 ``T`` (adding the element where the file left it out)."""
    from lxml import etree

    o = joint.find("origin")
    if o is None:
        o = etree.SubElement(joint, "origin")
    o.set("xyz", _fmt(T[:3, 3]))
    o.set("rpy", _fmt(np_rpy_from_matrix(T[:3, :3])))


def _with_fixed_links(root, added) -> str:
    """The URDF text of ``root`` with a fixed link ``child`` at ``T`` on ``parent`` for each of ``added``."""
    from lxml import etree

    for parent, child, T in added:
        root.append(etree.Comment(f" added by diffeocal export: {child} "))
        etree.SubElement(root, "link", name=child)
        j = etree.SubElement(root, "joint", name=f"{child}_joint", type="fixed")
        etree.SubElement(j, "parent", link=parent)
        etree.SubElement(j, "child", link=child)
        etree.SubElement(j, "origin", xyz=_fmt(T[:3, 3]), rpy=_fmt(np_rpy_from_matrix(T[:3, :3])))
    etree.indent(root)
    return '<?xml version="1.0"?>\n' + etree.tostring(root, encoding="unicode") + "\n"


def _branches(chain) -> list[tuple[str, tuple[int, ...], np.ndarray]]:
    """``(tip link, joint indices, E)`` per branch of a URDF chain or tree: ``E`` (4x4) the fixed transform from
    the branch's last moving joint to the frame its measured points are given in."""
    from diffeocal.robots.tree import TreeChain

    if isinstance(chain, TreeChain):
        return [(t, p, np_xyz_rpy_matrix(np.asarray(x), np.asarray(r))) for t, p, x, r in
                zip(chain.tips, chain.paths, np.asarray(chain.end_xyz), np.asarray(chain.end_rpy))]
    return [(chain.tip_link, tuple(range(chain.n_joints)),
             np_xyz_rpy_matrix(np.asarray(chain.tip_xyz), np.asarray(chain.tip_rpy)))]


def _at_origin(chain) -> bool:
    """Whether a nominal chain's ``base`` is the identity (a model whose nominal base was moved has no file)."""
    return bool(np.allclose(np.asarray(chain.base), np.eye(4), rtol=0, atol=1e-12))


def _urdf_elements(path: Path, *new_links: str):
    """``(root, by_child)``: the robot's URDF read and checked as ``load_urdf`` reads it (size, UTF-8, XML, a
    ``<robot>``), its ``<joint>`` elements by child link; refuses ``new_links`` that the file names already."""
    data = read_robot_bytes(path, MAX_URDF_BYTES, URDFChainError, missing="no such URDF file")
    decode_utf8(path, data, URDFChainError)
    root = _parse_xml(path, data)
    _check_urdf_xml(path, root)
    _check_names({lk.get("name") for lk in root.findall("link")}, *new_links)
    return root, {j.find("child").get("link"): j for j in root.findall("joint")}


def _same_chain(a, b) -> bool:
    """Whether two URDF chains or trees have the same joints, couplings, origins, axes and ends (to 1e-9)."""
    if type(inner(a)) is not type(inner(b)) or couplings(a) != couplings(b):
        return False
    a, b = inner(a), inner(b)
    close = lambda u, v: np.allclose(np.asarray(u), np.asarray(v), rtol=0, atol=1e-9)  # noqa: E731
    return (a.joint_names == b.joint_names and a.joint_types == b.joint_types and close(a.origin_xyz, b.origin_xyz)
            and close(a.origin_rpy, b.origin_rpy) and close(a.axes, b.axes) and close(a.base, b.base)
            and all(ta == tb and pa == pb and close(Ea, Eb) for (ta, pa, Ea), (tb, pb, Eb) in
                    zip(_branches(a), _branches(b))) and len(_branches(a)) == len(_branches(b)))


def markers_urdf_text(nominal, corrected, *, source: str | Path, sensor_link: str = SENSOR_LINK,
                      tool_link: str = TOOL_LINK) -> str:
    """A model measured at several markers (:class:`~diffeocal.robots.markers.MarkerChain` on a URDF chain, or on
    several tips of a URDF tree) as the robot's own URDF ``source``, corrected: every moving joint's origin as
    :func:`urdf_text` writes it (a joint shared by branches once), the sensor frame, and one fixed link
    ``<tool_link>_<j>`` per marker ``j`` on the link it sits on, at its identified position. ``nominal`` and
    ``corrected``: the markers models before and after the fit (the geometry alone: no elastic stage)."""
    from diffeocal.robots.markers import flange, point_links
    from diffeocal.robots.tree import load_tree

    nom, cor = nominal.chain, corrected.chain
    if not isinstance(inner(nom), URDFChain) and point_links(nominal) is None:
        raise ExportError(f"--format urdf of a model of several measured points needs a URDF robot; this one is a "
                          f"{type(inner(nom)).__name__}: calibrate on one point (--columns ...;p=X,Y,Z) to export it")
    if source is None:
        raise ExportError("a model of several measured points is exported into the robot's own URDF: give it with "
                          "--robot (Python: source=)")
    path = Path(source)
    links = point_links(nominal)
    if links is None:
        chain = flange(load_urdf(path, tip=inner(nom).tip_link, base_link=inner(nom).base_link))
    else:
        chain = load_tree(path, list(inner(nom).tips), base_link=inner(nom).base_link).chain  # (its branches' order)
    if not (_same_chain(chain, nom) and _at_origin(inner(nom))):
        raise ExportError(f"{path}: its joints to {', '.join(dict.fromkeys(links or (inner(nom).tip_link,)))} are "
                          f"not the model's nominal robot (joints, couplings, origins, axes or base differ); give "
                          f"the URDF the model was calibrated with")
    nom, cor = inner(nom), inner(cor)
    frames = _frames(cor)
    _check_lengths(frames, cor.joint_names)
    points = np.asarray(corrected.points, dtype=float)
    names = [f"{tool_link}_{j}" for j in range(1, len(points) + 1)]
    root, by_child = _urdf_elements(path, sensor_link, *names)
    index = {n: i for i, n in enumerate(nom.joint_names)}
    ends = {}  # tip link -> the file's fixed transform after the branch's last moving joint, and the model's
    done = set()
    for tip, _, E_model in _branches(cor):
        pending = np.eye(4)
        for j in _path_joints(by_child, tip, nom.base_link):
            if j.get("type") == "fixed":
                pending = pending @ _matrix(j)
                continue
            k = index[j.get("name")]
            if k not in done:  # a joint shared by two branches: its origin is the same from either
                _set_origin(j, np.linalg.inv(pending) @ frames[k])
                done.add(k)
            pending = np.eye(4)
        # The file's fixed joints after the last moving one give the tip link; the model's points are in E_model.
        ends[tip] = np.linalg.inv(pending) @ E_model
    tips = links or (nom.tip_link,) * len(points)
    added = [(tip, name, ends[tip] @ np_xyz_rpy_matrix(t, np.zeros(3))) for tip, name, t in zip(tips, names, points)]
    added.append((nom.base_link, sensor_link, np.linalg.inv(sensor_from_base(nom, cor))))
    return _with_fixed_links(root, added)


def dh_toml(chain: DHChain, *, header: str = "") -> str:
    """The DH table ``chain`` in the TOML robot format (``robots.spec``; angles in radians, lengths in metres,
    every number as the shortest string that reads back to the same double). ``header``: comment lines."""
    coupling = couplings(chain)
    chain = inner(chain)
    if not isinstance(chain, DHChain):
        raise ExportError(f"a DH table needs a DH robot, not {type(chain).__name__}")
    num = lambda v: repr(float(v) + 0.0)  # noqa: E731
    vec = lambda v: "[" + ", ".join(num(x) for x in np.asarray(v).reshape(-1)) + "]"  # noqa: E731
    lines = [f"# {h}" if h else "#" for h in header.splitlines()]
    lines += [f'convention = "{"modified" if chain.modified else "standard"}"', 'angle_unit = "rad"',
              f"tool = {vec(chain.tool)}", f"tool_rpy = {vec(chain.tool_rpy)}",
              "base = [" + ", ".join(vec(r) for r in np.asarray(chain.base)) + "]"]
    for a, al, d, th, rev, c in zip(np.asarray(chain.a), np.asarray(chain.alpha), np.asarray(chain.d),
                                    np.asarray(chain.theta), chain.revolute, coupling):
        lines += ["", "[[joints]]", f"a = {num(a)}", f"alpha = {num(al)}", f"d = {num(d)}", f"theta = {num(th)}",
                  f'type = "{"revolute" if rev else "prismatic"}"']
        if c is not None:  # rows numbered from 1, as the reader takes them
            lines += ["coupling = { " + ", ".join(f'"{k + 1}" = {num(v)}' for k, v in c["joints"].items()) + " }",
                      f"coupling_offset = {num(c['offset'])}"]
    text = "\n".join(lines) + "\n"
    # Read back as `--robot corrected.toml` would: a table its reader refuses is not written.
    import tomllib

    from diffeocal.robots.spec import _dh_from_table

    try:
        _dh_from_table(Path("the corrected DH table"), tomllib.loads(text))
    except RobotSpecError as e:
        # (the reader's hint at a table in millimetres does not apply to a table computed in metres)
        raise ExportError(str(e).replace(" (is the table in millimetres?)", "") + UNPHYSICAL) from None
    return text
