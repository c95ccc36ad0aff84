"""Random serial chains as URDF text, for property tests."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st


def _rot(rpy):
    r, p, y = rpy
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def chain_urdf(seed: int, n: int, types: list[str], fixed_between: list[bool], name: str = "chain") -> str:
    """A URDF of ``n`` movable joints of the given types, with random axes, offsets and inertias."""
    rng = np.random.default_rng(seed)
    f = lambda v: " ".join(f"{x:.17g}" for x in v)  # noqa: E731
    lines = ['<?xml version="1.0"?>', f'<robot name="{name}">', '  <link name="base"/>']
    parent = "base"
    for i in range(n):
        if fixed_between[i]:
            lines += [
                f'  <joint name="fix_{i}" type="fixed"><parent link="{parent}"/><child link="spacer_{i}"/>',
                f'    <origin xyz="{f(rng.uniform(-0.2, 0.2, 3))}" rpy="{f(rng.uniform(-3, 3, 3))}"/>',
                "  </joint>",
                f'  <link name="spacer_{i}">{_inertial(rng, f)}</link>',
            ]
            parent = f"spacer_{i}"
        kind = types[i]
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        if kind == "prismatic":
            limit = '<limit lower="-0.4" upper="0.6" effort="200" velocity="1.5"/>'
        elif kind == "revolute":
            lo = rng.uniform(-3, -0.5)
            limit = f'<limit lower="{lo:.17g}" upper="{rng.uniform(0.5, 3):.17g}" effort="80" velocity="3"/>'
        else:
            limit = '<limit effort="40" velocity="4"/>'
        lines += [
            f'  <joint name="j{i}" type="{kind}"><parent link="{parent}"/><child link="l{i}"/>',
            f'    <origin xyz="{f(rng.uniform(-0.4, 0.4, 3))}" rpy="{f(rng.uniform(-3, 3, 3))}"/>',
            f'    <axis xyz="{f(axis)}"/>{limit}',
            f'    <dynamics damping="{rng.uniform(0, 2):.17g}" friction="{rng.uniform(0, 3):.17g}"/></joint>',
            f'  <link name="l{i}">{_inertial(rng, f)}</link>',
        ]
        parent = f"l{i}"
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def _inertial(rng, f) -> str:
    m = rng.uniform(0.1, 5)
    # Principal moments that satisfy the triangle inequality, rotated arbitrarily.
    a, b = rng.uniform(0.01, 0.5, 2)
    c = rng.uniform(abs(a - b) + 1e-3, a + b)
    rot = _rot(rng.uniform(-3, 3, 3))
    inertia = rot @ np.diag([a, b, c]) @ rot.T
    i = inertia
    return (
        f'<inertial><origin xyz="{f(rng.uniform(-0.2, 0.2, 3))}" rpy="0 0 0"/><mass value="{m:.17g}"/>'
        f'<inertia ixx="{i[0, 0]:.17g}" ixy="{i[0, 1]:.17g}" ixz="{i[0, 2]:.17g}" iyy="{i[1, 1]:.17g}" '
        f'iyz="{i[1, 2]:.17g}" izz="{i[2, 2]:.17g}"/></inertial>'
    )


@st.composite
def chains(draw, min_joints: int = 2, max_joints: int = 7):
    n = draw(st.integers(min_joints, max_joints))
    types = draw(st.lists(st.sampled_from(["revolute", "prismatic", "continuous"]), min_size=n, max_size=n))
    fixed = draw(st.lists(st.booleans(), min_size=n, max_size=n))
    seed = draw(st.integers(0, 2**32 - 1))
    return chain_urdf(seed, n, types, fixed)


def chain_table(tmp_path_factory, chain: str, **build):
    """Build the table of a random chain's URDF: ``(robot, table path)``; ``build`` goes to build_table."""
    from csm.tablegen import build_table, load_urdf

    d = tmp_path_factory.mktemp("chain")
    (d / "c.urdf").write_text(chain)
    robot = load_urdf(d / "c.urdf", allow_nonphysical=True)
    build_table(robot, d / "c.csm", workers=1, **build)
    return robot, d / "c.csm"
