"""The Inspire MJCF as a kinematic URDF with mimic joints, for URDF-based tools (pinocchio, dex-retargeting).

Joint and link names follow the dex-urdf Inspire hand (`base`, `*_proximal_joint`, `thumb_tip`, ...), so the
dex-retargeting Inspire configs work unchanged; the coupled joints carry `<mimic>` tags from the variant config.
"""
from __future__ import annotations

import numpy as np

from . import inspire as ins


def _rpy(R: np.ndarray) -> tuple[float, float, float]:
    # URDF rpy: R = Rz(yaw) Ry(pitch) Rx(roll)
    pitch = float(np.arcsin(-np.clip(R[2, 0], -1.0, 1.0)))
    roll = float(np.arctan2(R[2, 1], R[2, 2]))
    yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    return roll, pitch, yaw


def _v(x) -> str:
    return " ".join(f"{float(a):.9g}" for a in x)


def build_urdf(hand: str = "right", variant: str = "dexurdf") -> str:
    """URDF text of one hand and variant (same tree, joint axes and sites as the MJCF)."""
    import mujoco

    k = ins._kin(hand, variant)
    mj = k.mj
    cfg = ins.load_config(variant)
    C, c0 = cfg.coupling()
    lo, hi = np.asarray(cfg.lower), np.asarray(cfg.upper)
    name = lambda o, i: mujoco.mj_id2name(mj, o, i)
    inertial = ('    <inertial><origin xyz="0 0 0"/><mass value="0.01"/>'
                '<inertia ixx="1e-6" ixy="0" ixz="0" iyy="1e-6" iyz="0" izz="1e-6"/></inertial>')
    out = ['<?xml version="1.0"?>', f'<robot name="inspire_hand_{hand}">']
    for b in range(1, mj.nbody):
        out += [f'  <link name="{name(mujoco.mjtObj.mjOBJ_BODY, b)}">', inertial, "  </link>"]
    for b in range(2, mj.nbody):
        parent = name(mujoco.mjtObj.mjOBJ_BODY, mj.body_parentid[b])
        child = name(mujoco.mjtObj.mjOBJ_BODY, b)
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, mj.body_quat[b])
        j = [i for i in range(mj.njnt) if mj.jnt_bodyid[i] == b][0]
        jn = name(mujoco.mjtObj.mjOBJ_JOINT, j)
        slot = ins.JOINTS.index(jn)
        src = int(np.argmax(np.abs(C[slot])))
        ratio, off = C[slot, src], c0[slot]
        jl, jh = sorted((ratio * lo[src] + off, ratio * hi[src] + off))
        out += [f'  <joint name="{jn}" type="revolute">',
                f'    <origin xyz="{_v(mj.body_pos[b])}" rpy="{_v(_rpy(R.reshape(3, 3)))}"/>',
                f'    <parent link="{parent}"/>', f'    <child link="{child}"/>',
                f'    <axis xyz="{_v(mj.jnt_axis[j])}"/>',
                f'    <limit lower="{jl:.9g}" upper="{jh:.9g}" effort="1" velocity="1"/>']
        if ins.JOINTS[slot] not in ins.ACTUATED:
            out.append(f'    <mimic joint="{ins.ACTUATED[src]}" multiplier="{ratio:.9g}" offset="{off:.9g}"/>')
        out.append("  </joint>")
    for s in range(mj.nsite):
        sn = name(mujoco.mjtObj.mjOBJ_SITE, s)
        if not sn.endswith("_tip"):
            continue
        out += [f'  <link name="{sn}">', inertial, "  </link>",
                f'  <joint name="{sn}_joint" type="fixed">', f'    <origin xyz="{_v(mj.site_pos[s])}" rpy="0 0 0"/>',
                f'    <parent link="{name(mujoco.mjtObj.mjOBJ_BODY, mj.site_bodyid[s])}"/>',
                f'    <child link="{sn}"/>', "  </joint>"]
    out += ["</robot>", ""]
    return "\n".join(out)
