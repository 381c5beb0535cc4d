#!/usr/bin/env python3
"""Side-by-side reference for the speed issue: relax -> sum-up rounding -> fixed schedule for
the paper's two-satellite maneuver in the paper's own toolchain (CasADi, its bundled Ipopt 3.14
+ MUMPS), vectorized SX model, variables ordered by time step, exact derivatives.
Optional: `pip install casadi`, then `python3 scripts/casadi_reference.py [h ...]`.
Prints one line per step size: total wall time (building + solving), iterations per phase,
the multiplexed cost and the relaxed bound. Same formulation and tolerances as mux-ocp's
pipeline (bilinear relaxation, perspective cost, tol 1e-8, adaptive mu)."""
import sys, time, math
import numpy as np
import casadi as ca

T, TMAX, PMAX = 117.0, 0.05, 0.1
TARGETS = [(math.radians(45.0), 0.015), (math.radians(90.0), 0.015)]


def build(h, n, relaxed, mask=None):
    M = 2
    nvp = 5 if relaxed else 4              # c, s, pi, (v, w) | (u)
    nv = M * nvp
    X = ca.SX.sym("X", nv * (n + 1))
    Xm = ca.reshape(X, nv, n + 1)          # column t = step t (banded ordering)
    g, lbg, ubg = [], [], []
    J = 0
    lbx = -np.inf * np.ones((nv, n + 1))
    ubx = np.inf * np.ones((nv, n + 1))
    for i in range(M):
        o = i * nvp
        c, s, p = Xm[o, :n], Xm[o + 1, :n], Xm[o + 2, :n]
        cn, sn, pn = Xm[o, 1:], Xm[o + 1, 1:], Xm[o + 2, 1:]
        if relaxed and FORM == "perspective":
            # the other reference run of the notes: u itself a variable, |u| <= TMAX w, cost u^2/(2w)
            u, w = Xm[o + 3, :n], Xm[o + 4, :n]
            J += ca.sum2(u * u / (2 * w) / TMAX**2)
            g += [u - TMAX * w, -u - TMAX * w]
            lbg += [-np.inf * np.ones(2 * n)]
            ubg += [np.zeros(2 * n)]
        elif relaxed:
            v, w = Xm[o + 3, :n], Xm[o + 4, :n]
            u = w * v
            J += ca.sum2(w * v * v / 2 / TMAX**2)
        else:
            u = Xm[o + 3, :n]
            J += ca.sum2(u * u / 2 / TMAX**2)
        a = ca.sqrt(1 - (h * p) ** 2)
        b = h * p
        g += [cn - (c * a - s * b), sn - (s * a + c * b), (pn - (p + h * u)) / PMAX]
        lbg += [np.zeros(3 * n)]
        ubg += [np.zeros(3 * n)]
        thf, pif = TARGETS[i]
        err = ca.atan2(Xm[o + 1, n] * math.cos(thf) - Xm[o, n] * math.sin(thf), Xm[o, n] * math.cos(thf) + Xm[o + 1, n] * math.sin(thf))
        g += [err]
        lbg += [np.zeros(1)]
        ubg += [np.zeros(1)]
        lbx[o:o + 2, 0] = ubx[o:o + 2, 0] = [1.0, 0.0]
        lbx[o + 2, :], ubx[o + 2, :] = -PMAX, PMAX
        lbx[o + 2, 0] = ubx[o + 2, 0] = 0.0
        lbx[o + 2, n] = ubx[o + 2, n] = pif
        if relaxed:
            lbx[o + 3, :], ubx[o + 3, :] = -TMAX, TMAX
            lbx[o + 4, :], ubx[o + 4, :] = 0.0, 1.0
        else:
            lbx[o + 3, :], ubx[o + 3, :] = -TMAX, TMAX
            if mask is not None:
                off = ~mask[:, i]
                lbx[o + 3, :n][off] = 0.0
                ubx[o + 3, :n][off] = 0.0
        lbx[o + 3:o + nvp, n] = ubx[o + 3:o + nvp, n] = 0.0   # no control at t = N
    if relaxed:
        g += [Xm[4, :n] + Xm[9, :n]]
        lbg += [-np.inf * np.ones(n)]
        ubg += [np.ones(n)]
    G = ca.vertcat(*[ca.vec(e) for e in g])
    opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.tol": 1e-8, "ipopt.mu_strategy": "adaptive",
            "ipopt.mumps_pivot_order": 6, "ipopt.sb": "yes"}
    if not relaxed:
        opts.update({"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-6, "ipopt.bound_push": 1e-9,
                     "ipopt.warm_start_bound_push": 1e-9, "ipopt.warm_start_mult_bound_push": 1e-9})
    S = ca.nlpsol("S", "ipopt", {"x": X, "f": J, "g": G}, opts)
    return S, nv, nvp, lbx.flatten(order="F"), ubx.flatten(order="F"), np.concatenate(lbg), np.concatenate(ubg)


def start(h, n, nv, nvp, relaxed):
    x = np.zeros((nv, n + 1))
    for i, (thf, pif) in enumerate(TARGETS):
        o = i * nvp
        rate = thf / (n * h)
        th = np.linspace(0, thf, n + 1)
        x[o], x[o + 1], x[o + 2] = np.cos(th), np.sin(th), np.clip(rate, -PMAX, PMAX)
        if relaxed:
            x[o + 4, :n] = 0.5
    return x.flatten(order="F")


def run(h):
    n = int(round(T / h))
    t0 = time.perf_counter()
    S, nv, nvp, lbx, ubx, lbg, ubg = build(h, n, True)
    r = S(x0=start(h, n, nv, nvp, True), lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    it_relax = S.stats()["iter_count"]
    st_relax = S.stats()["return_status"]
    xr = np.array(r["x"]).reshape((nv, n + 1), order="F")
    bound = float(r["f"]) * TMAX**2
    # sum-up rounding with an idle choice
    w = np.stack([xr[4, :n], xr[9, :n]], axis=1)
    mask = np.zeros((n, 2), dtype=bool)
    dev = np.zeros(3)
    for t in range(n):
        p = np.append(dev[:2] + w[t], dev[2] + max(0.0, 1 - w[t].sum()))
        k = int(np.argmax(p))
        dev = p - np.eye(3)[k]
        if k < 2:
            mask[t, k] = True
    S2, nv2, nvp2, lbx2, ubx2, lbg2, ubg2 = build(h, n, False, mask)
    x2 = np.zeros((nv2, n + 1))
    for i in range(2):
        x2[i * 4:i * 4 + 3] = xr[i * 5:i * 5 + 3]
        u = xr[i * 5 + 3] * (xr[i * 5 + 4] if FORM == "bilinear" else 1.0)
        x2[i * 4 + 3, :n] = np.where(mask[:, i], np.clip(u[:n] / np.maximum(w[:, i], 1e-3), -TMAX, TMAX), 0.0)
    r2 = S2(x0=x2.flatten(order="F"), lbx=lbx2, ubx=ubx2, lbg=lbg2, ubg=ubg2)
    wall = time.perf_counter() - t0
    cost = float(r2["f"]) * TMAX**2
    if CSV:
        x = np.array(r2["x"]).reshape((nv2, n + 1), order="F")
        head = ["step", "time", "active"]
        for name in ["sat1", "sat2"]:
            head += [f"{name}.{c}" for c in ["R11", "R12", "R21", "R22", "pi", "tau"]]
        head += ["z1", "z2"]
        rows = [",".join(head)]
        for t in range(n + 1):
            act = "+".join(nm for i, nm in enumerate(["sat1", "sat2"]) if t < n and x[i * 4 + 3, t] != 0.0)
            row = [str(t), repr(t * h), act]
            for i in range(2):
                c, s_, pi = x[i * 4, t], x[i * 4 + 1, t], x[i * 4 + 2, t]
                row += [repr(float(c)), repr(float(-s_)), repr(float(s_)), repr(float(c)), repr(float(pi)), repr(float(x[i * 4 + 3, t])) if t < n else ""]
            row += ["0", "0"]
            rows.append(",".join(row))
        open(CSV, "w").write("\n".join(rows) + "\n")
    print(f"casadi {ca.__version__} {FORM} h={h} N={n}: total {wall:.3f} s | relax {st_relax} {it_relax} it | "
          f"schedule {S2.stats()['return_status']} {S2.stats()['iter_count']} it | cost {cost:.9e} bound {bound:.9e}")


CSV = None
FORM = "bilinear"

if __name__ == "__main__":
    args = sys.argv[1:]
    if "--csv" in args:
        k = args.index("--csv")
        CSV = args[k + 1]
        del args[k:k + 2]
    if "--form" in args:
        k = args.index("--form")
        FORM = args[k + 1]
        del args[k:k + 2]
    for h in [float(a) for a in args] or [0.5, 0.1]:
        run(h)
