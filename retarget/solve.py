"""Retargeting solvers between the Inspire hand and MANO, both directions.

Both are Levenberg-Marquardt with a fixed number of iterations (a static graph), per frame, vmapped over any
leading dims, warm-startable, and differentiable by unrolling (the accept/reject of a step is a `where`).

MANO -> Inspire is vector retargeting: wrist -> tip and thumb tip -> finger tip vectors of the robot match the
human's, scaled per fingertip, with a Huber loss on each vector's error (as iteratively reweighted least squares),
a smoothness term to the previous frame (`q_init`), and box limits (projected steps).

Inspire -> MANO fits the 25 parameters of a natural MANO subspace (per finger: MCP flexion and abduction, PIP and
DIP flexion; the thumb's three joints free) so that MANO's fingertips match the robot's de-scaled fingertips and
MANO's phalanges point like the robot's, with a weak prior (DIP follows PIP, no abduction) for what is left free.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import _lanes as ln
from . import frames
from . import inspire as ins
from . import mano as mn

_MANO_TIPS = (16, 17, 18, 19, 20)   # thumb, index, middle, ring, pinky in mano_fk's 21
_DIP_PER_PIP = 0.7                    # natural DIP/PIP flexion coupling of the human fingers
_HYPEREXT_WEIGHT = 0.05               # m per rad of MANO finger hyperextension (a soft joint limit)
_CPU_CHUNK = 256                      # frames per chunk of the lanes solver on the CPU (its state stays in L2)


def _safe_norm(x, axis=-1):
    return jnp.sqrt(jnp.sum(x * x, axis) + 1e-12)


def _unit(x):
    return x / _safe_norm(x)[..., None]


def _batch(fn, *args, nd):
    """vmap `fn` over the leading dims of `args` (args[i] has nd[i] trailing dims), broadcasting them together."""
    lead = jnp.broadcast_shapes(*(a.shape[:a.ndim - n] for a, n in zip(args, nd)))
    flat = [jnp.broadcast_to(a, lead + a.shape[a.ndim - n:]).reshape((-1,) + a.shape[a.ndim - n:])
            for a, n in zip(args, nd)]
    out = jax.vmap(fn)(*flat)
    return jax.tree.map(lambda o: o.reshape(lead + o.shape[1:]), out)


def _lm(residual_and_jac, cost, x0, iters, lower=None, upper=None, extra_grad=None):
    """Fixed-iteration LM on a least-squares-like cost.

    residual_and_jac(x) -> (H [n,n], g [n]) the Gauss-Newton system at x; cost(x) -> scalar. Returns x.
    """
    def clip(x):
        return x if lower is None else jnp.clip(x, lower, upper)

    def body(_, state):
        x, f, mu = state
        H, g = residual_and_jac(x)
        n = x.shape[0]
        A = H + mu * (jnp.diag(jnp.diag(H)) + 1e-9 * jnp.eye(n, dtype=x.dtype))
        if lower is not None:   # projected Newton: joints held at a limit the gradient pushes against
            held = (x <= lower) & (g > 0) | (x >= upper) & (g < 0)
            A = jnp.where(held[:, None] | held[None, :], jnp.eye(n, dtype=x.dtype), A)
            g = jnp.where(held, 0.0, g)
        x_new = clip(x - jnp.linalg.solve(A, g))
        f_new = cost(x_new)
        ok = f_new < f
        return (jnp.where(ok, x_new, x), jnp.where(ok, f_new, f),
                jnp.clip(jnp.where(ok, mu * 0.3, mu * 5.0), 1e-6, 1e6))

    x0 = clip(x0)
    x, _, _ = jax.lax.fori_loop(0, iters, body, (x0, cost(x0), jnp.asarray(1e-3, x0.dtype)))
    return x


# --- MANO -> Inspire -----------------------------------------------------------------------------------------------
def _robot_targets(kp_mano, hand, variant):
    """Human keypoints (MANO frame, wrist-relative) -> scaled fingertip targets in the Inspire frame.

    kp_mano: [..., 21, 3] -> [..., 5, 3].
    """
    s = jnp.asarray(ins.load_config(variant).retarget.scaling, kp_mano.dtype)
    tips = frames.mano_to_inspire_frame(kp_mano[..., jnp.array(_MANO_TIPS), :], hand)
    return tips * s[:, None]


def _vectors(tips):
    """[5, 3] tips (thumb first) -> [9, 3]: wrist -> tip (5), thumb tip -> finger tip (4)."""
    return jnp.concatenate([tips, tips[1:] - tips[:1]], 0)


_VEC_JAC = np.concatenate([np.eye(5), np.eye(5)[1:] - np.eye(5)[:1]], 0)   # [9, 5]: d vectors / d tips


def _solve_inspire_one(target_tips, q_init, has_init, hand, variant, iters, impl):
    cfg = ins.load_config(variant)
    rt = cfg.retarget
    dt = target_tips.dtype
    lo, hi = (jnp.asarray(x, dt) for x in ins.limits(variant))
    target = _vectors(target_tips)
    w_vec = jnp.asarray([1.0] * 5 + [rt.tip_to_tip_weight] * 4, dt)
    delta = rt.huber_delta
    c = 1.0 / (5.0 * delta)            # dex-retargeting: mean over the 5 vectors of SmoothL1(beta=delta)
    lam = jnp.where(has_init, rt.smooth_weight, 0.0).astype(dt)
    q_prev = q_init
    tips_idx = jnp.array(ins.TIPS)
    V = jnp.asarray(_VEC_JAC, dt)

    def resid(q):
        kp = ins.inspire_fk(q, hand, variant, impl)
        return _vectors(kp[tips_idx] - kp[0]) - target

    def cost(q):
        d = _safe_norm(resid(q))
        hub = jnp.where(d <= delta, 0.5 * d * d, delta * (d - 0.5 * delta))
        return c * jnp.sum(w_vec * hub) + lam * jnp.sum((q - q_prev) ** 2)

    def system(q):
        kp, jac = ins.fk_and_jacobian(q, hand, variant, impl)
        r = _vectors(kp[tips_idx] - kp[0]) - target                           # [9, 3]
        J = jnp.einsum("vt,txa->vxa", V, jac[tips_idx] - jac[0][None])         # [9, 3, 6]
        d = _safe_norm(r)
        w = c * w_vec * jnp.where(d <= delta, 1.0, delta / d)                 # IRLS weights of the Huber loss
        H = jnp.einsum("v,vxa,vxb->ab", w, J, J) + 2.0 * lam * jnp.eye(6, dtype=dt)
        g = jnp.einsum("v,vxa,vx->a", w, J, r) + 2.0 * lam * (q - q_prev)
        return H, g

    x0 = jnp.where(has_init, q_init, jnp.asarray(rt.init, dt))
    return _lm(system, cost, x0, iters, lo, hi)


def _solve_inspire_lanes(target_tips, q_init, hand, variant, iters):
    """The same LM as `_solve_inspire_one` on batch lanes (see `_lanes`), one FK + Jacobian per iteration.

    target_tips: [5][3] values, q_init: 6 values or None -> q: 6 values. Each iteration evaluates the cost, the
    Gauss-Newton system and the accept test at the candidate together; a rejected candidate keeps the last
    accepted point's system, so the iterates are those of `_lm` with one FK instead of two per iteration.
    """
    rt = ins.load_config(variant).retarget
    lo, hi = ins.limits(variant)
    tips = [ins.KEYPOINTS.index(n) for n in ("wrist",)] + list(ins.TIPS)
    delta = rt.huber_delta
    c = 1.0 / (5.0 * delta)
    lam = rt.smooth_weight if q_init is not None else 0.0
    # (tip, minus tip, weight): wrist -> tip (5), thumb tip -> finger tip (4) unless weighted out
    vecs = [(i, None, 1.0) for i in range(5)]
    if rt.tip_to_tip_weight:
        vecs += [(i, 0, rt.tip_to_tip_weight) for i in range(1, 5)]

    def system(q, fk):
        pos, jac = fk
        wrist, wjac = pos[0], jac[0]
        H = [[0.0] * 6 for _ in range(6)]
        g = [0.0] * 6
        f = 0.0
        for i, m, wv in vecs:
            # wrist-relative tips; the minus tip (or the wrist) subtracted with its Jacobian
            ref, rjac = (wrist, wjac) if m is None else (pos[1 + m], jac[1 + m])
            r = ln.vsub(ln.vsub(pos[1 + i], ref), target_tips[i] if m is None
                        else ln.vsub(target_tips[i], target_tips[m]))
            Jv = [[ln.sub(jac[1 + i][x][a], rjac[x][a]) for a in range(6)] for x in range(3)]
            d = jnp.sqrt(ln.dot(r, r) + 1e-12)
            hub = jnp.where(d <= delta, 0.5 * d * d, delta * (d - 0.5 * delta))
            w = (c * wv) * jnp.where(d <= delta, 1.0, delta / d)      # IRLS weights of the Huber loss
            f = ln.add(f, ln.mul(c * wv, hub))
            for a in range(6):
                g[a] = ln.add(g[a], ln.mul(w, ln.dot([Jv[x][a] for x in range(3)], r)))
                for b in range(a, 6):
                    H[a][b] = ln.add(H[a][b], ln.mul(w, ln.dot([Jv[x][a] for x in range(3)],
                                                             [Jv[x][b] for x in range(3)])))
        for a in range(6):
            for b in range(a):
                H[a][b] = H[b][a]
        if lam:
            for a in range(6):
                e = ln.sub(q[a], q_init[a])
                f = ln.add(f, ln.mul(lam, ln.mul(e, e)))
                g[a] = ln.add(g[a], ln.mul(2.0 * lam, e))
                H[a][a] = ln.add(H[a][a], 2.0 * lam)
        return f, H, g

    def fk(q):
        return ln.pack(ins.fk_lanes(q, tips, hand, variant), like)

    def accept(state):
        """Tests the candidate against the last accepted point; keeps the better one and its system."""
        x, f, H, g, mu, xc, fkc = state
        fc, Hc, gc = system(xc, ln.unpack(fkc))
        ok = fc < f
        pick = lambda new, old: jnp.where(ok, new, old)
        return ([pick(n, o) for n, o in zip(xc, x)], pick(fc, f),
                ln.pack([[pick(n, o) for n, o in zip(rn, ro)] for rn, ro in zip(ln.dense(Hc, like), ln.unpack(H))]),
                [pick(n, o) for n, o in zip(ln.dense(gc, like), g)],
                jnp.clip(jnp.where(ok, mu * 0.3, mu * 5.0), 1e-6, 1e6))

    def body(_, state):
        # the candidate's FK is carried to the next iteration, so it is computed once, not inside every fusion
        # that reads it
        x, f, H, g, mu = accept(state)
        H = [[h if pattern[a][b] else 0.0 for b, h in enumerate(row)] for a, row in enumerate(ln.unpack(H))]
        A = [[ln.add(ln.mul(1.0 + mu, H[a][b]), 1e-9 * mu) if a == b else H[a][b] for b in range(6)] for a in range(6)]
        # projected Newton: a joint at a limit that the gradient pushes outwards stays there, out of the system,
        # so the step of the others is not computed as if it moved (clipping it afterwards stalls the solve)
        held = [(x[a] <= lo[a]) & (g[a] > 0) | (x[a] >= hi[a]) & (g[a] < 0) for a in range(6)]
        A = [[jnp.where(held[a], 1.0, A[a][a]) if a == b else
              (0.0 if ln.const(A[a][b]) and A[a][b] == 0 else jnp.where(held[a] | held[b], 0.0, A[a][b]))
              for b in range(6)] for a in range(6)]
        step = ln.solve_spd(A, [jnp.where(held[a], 0.0, g[a]) for a in range(6)])
        xc = [jnp.clip(ln.sub(x[a], step[a]), lo[a], hi[a]) for a in range(6)]
        return x, f, ln.pack(H, like, dense=True), g, mu, xc, fk(xc)

    like = next(v for row in target_tips for v in row if not ln.const(v))
    x0 = [jnp.clip(ln.dense(v, like), lo[a], hi[a]) for a, v in enumerate(q_init if q_init is not None else rt.init)]
    fk0 = fk(x0)
    _, H0, _ = system(x0, ln.unpack(fk0))       # traced for its structural zeros only
    pattern = [[not (ln.const(v) and v == 0) for v in row] for row in H0]
    zero = jnp.zeros_like(like)
    state = (x0, zero + jnp.inf, ln.pack(H0, like, dense=True), [zero] * 6, zero + 1e-3 / 0.3, x0, fk0)
    state = jax.lax.fori_loop(0, iters, body, state)
    return accept(state)[0]


def _lanes_of(x):
    """[N, *dims] -> nested lists over dims of [N] arrays (one lane per scalar)."""
    def split(y):
        return y if y.ndim == 1 else [split(y[i]) for i in range(y.shape[0])]
    return split(jnp.moveaxis(x, 0, -1))


@functools.partial(jax.jit, static_argnames=("hand", "variant", "iters", "impl"))
def keypoints_to_inspire(keypoints, hand: str = "right", q_init=None, variant: str = "dexurdf",
                         iters: int | None = None, impl: str = "chain"):
    """Vector retargeting of human hand keypoints (MANO model frame, wrist at origin) to Inspire joint angles.

    keypoints: [..., 21, 3] (mano_fk order), q_init: [..., 6] or None -> q [..., 6] (ACTUATED order).
    With q_init, the solve starts there and is pulled towards it (smoothness to the previous frame).
    impl="chain" solves all frames together on batch lanes over the lean FK of the MJCF; impl="mjx" solves each
    frame (vmapped) on `mjx.kinematics` (the same result, slower; a reference).
    """
    keypoints = jnp.asarray(keypoints, jnp.result_type(float))
    if keypoints.shape[-2:] != (21, 3):
        raise ValueError(f"keypoints must be [..., 21, 3], got shape {keypoints.shape}")
    if impl not in ("chain", "mjx"):
        raise ValueError(f"unknown impl {impl!r}; expected 'chain' or 'mjx'")
    iters = ins.load_config(variant).retarget.iters if iters is None else iters
    has = q_init is not None
    qi = jnp.zeros(keypoints.shape[:-2] + (6,), keypoints.dtype) if q_init is None else jnp.asarray(q_init, keypoints.dtype)
    if qi.shape[-1] != 6:
        raise ValueError(f"q_init must be [..., 6], got shape {qi.shape}")
    if impl == "mjx":
        fn = lambda kp, q0: _solve_inspire_one(_robot_targets(kp, hand, variant), q0, has, hand, variant, iters, impl)
        return _batch(fn, keypoints, qi, nd=(2, 1))
    lead = jnp.broadcast_shapes(keypoints.shape[:-2], qi.shape[:-1])
    tips = jnp.broadcast_to(keypoints[..., jnp.array(_MANO_TIPS), :], lead + (5, 3)).reshape(-1, 5, 3)
    return _solve_lanes(_lanes_of(tips), qi if has else None, lead, hand, variant, iters)


def _solve_lanes(tips_mano, q_init, lead, hand, variant, iters):
    """Human fingertips (MANO frame, [5][3] lanes) -> q [*lead, 6]: scaled into the Inspire frame, then solved."""
    s = ins.load_config(variant).retarget.scaling
    Rm = frames.wrist_correction(hand)      # v_inspire = v_mano @ Rm (`frames.mano_to_inspire_frame`)
    target = [[ln.mul(s[i], ln.total(ln.mul(ln.snap(Rm[j, x]), tips_mano[i][j]) for j in range(3)))
               for x in range(3)] for i in range(5)]
    like = next(v for row in target for v in row if not ln.const(v))
    x = jnp.stack([ln.dense(v, like) for row in target for v in row])                   # [15, N]
    if q_init is not None:
        x = jnp.concatenate([x, jnp.broadcast_to(q_init, lead + (6,)).reshape(-1, 6).T.astype(x.dtype)])

    def solve(x):
        t = [[x[3 * i + j] for j in range(3)] for i in range(5)]
        return jnp.stack(_solve_inspire_lanes(t, None if q_init is None else list(x[15:]), hand, variant, iters))

    n = x.shape[1]
    if jax.default_backend() == "cpu" and n > 2 * _CPU_CHUNK:
        # on the CPU, chunks that stay in cache: the whole batch's lanes would not (the GPU wants it whole)
        c = -(-n // _CPU_CHUNK)
        x = jnp.pad(x, ((0, 0), (0, c * _CPU_CHUNK - n)), mode="edge").reshape(x.shape[0], c, _CPU_CHUNK)
        q = jax.lax.map(solve, jnp.moveaxis(x, 1, 0))                                  # [c, 6, chunk]
        q = jnp.moveaxis(q, 0, 1).reshape(6, -1)[:, :n]
    else:
        q = solve(x)
    return q.T.reshape(lead + (6,))


@functools.partial(jax.jit, static_argnames=("hand", "variant", "iters", "skeleton", "impl"))
def mano_to_inspire(pose, hand: str = "right", q_init=None, variant: str = "dexurdf", iters: int | None = None,
                    skeleton: mn.Skeleton | None = None, impl: str = "chain"):
    """MANO poses -> Inspire joint angles within limits (vector retargeting; pose[:3] is ignored).

    pose: [..., 48], q_init: [..., 6] or None -> q [..., 6] (ACTUATED order).
    """
    pose = jnp.asarray(pose, jnp.result_type(float))
    if pose.shape[-1] != 48:
        raise ValueError(f"mano pose must be [..., 48], got shape {pose.shape}")
    if impl != "chain":
        kp = mn.mano_fk(pose.at[..., :3].set(0.0), hand, skeleton)
        return keypoints_to_inspire(kp, hand, q_init, variant, iters, impl)
    iters = ins.load_config(variant).retarget.iters if iters is None else iters
    qi = None if q_init is None else jnp.asarray(q_init, pose.dtype)
    if qi is not None and qi.shape[-1] != 6:
        raise ValueError(f"q_init must be [..., 6], got shape {qi.shape}")
    lead = pose.shape[:-1] if qi is None else jnp.broadcast_shapes(pose.shape[:-1], qi.shape[:-1])
    lanes = _lanes_of(jnp.broadcast_to(pose, lead + (48,)).reshape(-1, 48))
    # the global orient does not enter: constant zeros fold the wrist rotation away
    tips = mn.fk_lanes([0.0] * 3 + lanes[3:], mn.skeleton_for(hand, skeleton).rest, _MANO_TIPS)
    return _solve_lanes(tips, qi, lead, hand, variant, iters)


def mano_to_inspire_sequence(pose, hand: str = "right", q0=None, variant: str = "dexurdf",
                             iters: int | None = None, skeleton: mn.Skeleton | None = None):
    """A time series, each frame warm-started from (and smoothed towards) the previous solution.

    pose: [T, ..., 48], q0: [..., 6] or None -> q [T, ..., 6].
    """
    pose = jnp.asarray(pose, jnp.result_type(float))
    first = mano_to_inspire(pose[0], hand, q0, variant, iters, skeleton)

    def step(q, p):
        q = mano_to_inspire(p, hand, q, variant, iters, skeleton)
        return q, q

    _, rest = jax.lax.scan(step, first, pose[1:])
    return jnp.concatenate([first[None], rest], 0)


# --- Inspire -> MANO -----------------------------------------------------------------------------------------------
# subspace parameters z [25]: index, middle, ring, pinky x (mcp flex, mcp abd, pip, dip), thumb1..3 x (3 free)
_FINGER_JOINTS = {"index": (1, 2, 3), "middle": (4, 5, 6), "ring": (10, 11, 12), "pinky": (7, 8, 9)}
_FLEX, _ABD = np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])   # right-hand MANO axes: +z flexes, +y abducts
NUM_SUBSPACE = 25


@functools.lru_cache(maxsize=None)
def subspace_basis(hand: str = "right") -> np.ndarray:
    """B [45, 25] mapping the natural subspace to the 15 x 3 MANO finger pose (pose[3:] = B @ z)."""
    B = np.zeros((45, NUM_SUBSPACE))
    for n, f in enumerate(ins.FINGERS):
        mcp, pip, dip = _FINGER_JOINTS[f]
        c = 4 * n
        B[3 * (mcp - 1):3 * mcp, c] = _FLEX
        B[3 * (mcp - 1):3 * mcp, c + 1] = _ABD
        B[3 * (pip - 1):3 * pip, c + 2] = _FLEX
        B[3 * (dip - 1):3 * dip, c + 3] = _FLEX
    for t, j in enumerate((13, 14, 15)):
        B[3 * (j - 1):3 * j, 16 + 3 * t:19 + 3 * t] = np.eye(3)
    if hand == "left":
        B = B * np.tile([1.0, -1.0, -1.0], 15)[:, None]   # same articulation, mirrored axes (mirror_pose)
    elif hand != "right":
        raise ValueError(f"unknown hand {hand!r}; expected 'left' or 'right'")
    return B


# robot segment (keypoint a -> b) whose direction MANO's segment (c -> d) follows
_DIR_PAIRS = tuple(
    [(ins.KEYPOINTS.index(f"{f}_proximal"), ins.KEYPOINTS.index(f"{f}_intermediate"), m[0], m[1])
     for f, m in zip(ins.FINGERS, ((1, 2), (4, 5), (10, 11), (7, 8)))]
    + [(ins.KEYPOINTS.index(f"{f}_intermediate"), ins.KEYPOINTS.index(f"{f}_tip"), m[0], m[1])
       for f, m in zip(ins.FINGERS, ((2, 17), (5, 18), (11, 19), (8, 20)))]
    + [(ins.KEYPOINTS.index(a), ins.KEYPOINTS.index(b), c, d) for a, b, c, d in (
        ("thumb_pitch", "thumb_intermediate", 13, 14), ("thumb_intermediate", "thumb_distal", 14, 15),
        ("thumb_distal", "thumb_tip", 15, 16))])


def _solve_mano_one(q, z_init, has_init, hand, variant, iters, skeleton):
    rt = ins.load_config(variant).retarget
    dt = q.dtype
    kp_r = frames.inspire_to_mano_frame(ins.inspire_fk(q, hand, variant, "chain"), hand)      # [18, 3] MANO frame
    s = jnp.asarray(rt.scaling, dt)
    target_tips = kp_r[jnp.array(ins.TIPS)] / s[:, None]
    a, b, cc, dd = (jnp.array(x) for x in zip(*_DIR_PAIRS))
    target_dirs = _unit(kp_r[b] - kp_r[a])
    B = jnp.asarray(subspace_basis(hand), dt)
    w_dir, w_p = rt.mano_direction_weight, rt.mano_prior_weight
    rest = mn.skeleton_for(hand, skeleton).rest
    prior_w = np.full(NUM_SUBSPACE, 0.1)
    prior_w[1:16:4] = 1.0            # no abduction unless the tips ask for it
    prior_w[16:] = 0.3               # thumb: stay near the flat pose unless pulled
    prior_w = jnp.asarray(prior_w, dt)
    # human flexion range: no hyperextension of PIP / DIP, little of the MCP (one-sided, strong)
    flex_lo = np.full(NUM_SUBSPACE, -np.inf)
    flex_lo[0:16:4], flex_lo[2:16:4], flex_lo[3:16:4] = -0.2, 0.0, 0.0
    flex_idx = jnp.asarray(np.flatnonzero(np.isfinite(flex_lo)))
    flex_lo = jnp.asarray(flex_lo[np.isfinite(flex_lo)], dt)

    def resid(z):
        pose = jnp.concatenate([jnp.zeros((3,), dt), B @ z])
        kp = mn._fk_one(pose, rest)
        r_tip = (kp[jnp.array(_MANO_TIPS)] - target_tips).reshape(-1)
        r_dir = w_dir * (_unit(kp[dd] - kp[cc]) - target_dirs).reshape(-1)
        pip, dip = z[2:16:4], z[3:16:4]
        r_cpl = w_p * (dip - _DIP_PER_PIP * pip)
        r_lim = _HYPEREXT_WEIGHT * jnp.minimum(z[flex_idx] - flex_lo, 0.0)
        return jnp.concatenate([r_tip, r_dir, r_cpl, w_p * prior_w * z, r_lim])

    def cost(z):
        r = resid(z)
        return 0.5 * jnp.sum(r * r)

    def system(z):
        r = resid(z)
        J = jax.jacfwd(resid)(z)
        return J.T @ J, J.T @ r

    # cold start from the robot's own joint angles: MCP = proximal, PIP + DIP = intermediate
    q12 = ins.expand(q, variant)
    z0 = jnp.zeros((NUM_SUBSPACE,), dt)
    for n in range(4):
        z0 = z0.at[4 * n].set(q12[4 + 2 * n]).at[4 * n + 2].set(q12[5 + 2 * n] / (1 + _DIP_PER_PIP))
        z0 = z0.at[4 * n + 3].set(q12[5 + 2 * n] * _DIP_PER_PIP / (1 + _DIP_PER_PIP))
    z0 = jnp.where(has_init, z_init, z0)
    z = _lm(system, cost, z0, iters)
    return jnp.concatenate([frames.hand_orient(hand).astype(dt), B @ z])


@functools.partial(jax.jit, static_argnames=("hand", "variant", "iters", "skeleton"))
def inspire_to_mano(q, hand: str = "right", pose_init=None, variant: str = "dexurdf", iters: int | None = None,
                    skeleton: mn.Skeleton | None = None):
    """Inspire joint angles -> MANO pose whose keypoints follow the robot's (scaled) fingertips and phalanges.

    q: [..., 6] actuated or [..., 12] joints, pose_init: [..., 48] or None -> pose [..., 48]; pose[:3] is the MANO
    wrist orientation in the Inspire hand frame (`frames.hand_orient`), so `mano_fk(pose)` overlays `inspire_fk(q)`.
    A warm start is projected onto the natural subspace.
    """
    q = jnp.asarray(q, jnp.result_type(float))
    if q.shape[-1] == 12:
        q = q[..., [ins.JOINTS.index(j) for j in ins.ACTUATED]]
    elif q.shape[-1] != 6:
        raise ValueError(f"inspire q must be [..., 6] actuated or [..., 12] joints, got shape {q.shape}")
    iters = ins.load_config(variant).retarget.mano_iters if iters is None else iters
    has = pose_init is not None
    if has:
        pose_init = jnp.asarray(pose_init, q.dtype)
        if pose_init.shape[-1] != 48:
            raise ValueError(f"pose_init must be [..., 48], got shape {pose_init.shape}")
        z_init = pose_init[..., 3:] @ jnp.asarray(np.linalg.pinv(subspace_basis(hand)).T, q.dtype)
    else:
        z_init = jnp.zeros(q.shape[:-1] + (NUM_SUBSPACE,), q.dtype)
    fn = lambda qq, zz: _solve_mano_one(qq, zz, has, hand, variant, iters, skeleton)
    return _batch(fn, q, z_init, nd=(1, 1))


@functools.partial(jax.jit, static_argnames=("hand", "variant"))
def keypoints_tip_error(keypoints, q, hand: str = "right", variant: str = "dexurdf"):
    """Mean distance between the robot's fingertips and the scaled human fingertips (both wrist-relative).

    keypoints: [..., 21, 3] (MANO frame), q: [..., 6] -> [...] metres.
    """
    keypoints = jnp.asarray(keypoints, jnp.result_type(float))
    target = _batch(lambda kp: _robot_targets(kp, hand, variant), keypoints, nd=(2,))
    kp_r = ins.inspire_fk(q, hand, variant, "chain")[..., jnp.array(ins.TIPS), :]
    return jnp.mean(_safe_norm(kp_r - target), -1)


def tip_error(pose, q, hand: str = "right", variant: str = "dexurdf", skeleton: mn.Skeleton | None = None):
    """`keypoints_tip_error` for MANO poses (pose[:3] ignored).

    pose: [..., 48], q: [..., 6] -> [...] metres.
    """
    pose = jnp.asarray(pose, jnp.result_type(float))
    kp = mn.mano_fk(pose.at[..., :3].set(0.0), hand, skeleton)
    return keypoints_tip_error(kp, q, hand, variant)
