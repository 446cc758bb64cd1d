r"""The image model of a marker's window of pixels, and its Jacobian in the fitted parameters.

The fitted image model of a window of pixels is

    m = blur( I0 * b(r, c) * < T_others * exp(-mu_scale * mu * L(ray; marker)) >_pixel )

with b = exp(-sum_k a_k phi_k(r, c)) a low-order polynomial background in attenuation
(:mod:`~conecal.imaging.localise.background`) and < . > the mean over the pixel's rays:
``supersample`` x ``supersample`` sub-pixel rays (the offsets of
:func:`conecal.imaging.render.patch_rays`) in pixels near an edge of a shadow, one central ray in
pixels where the transmission is smooth (:mod:`~conecal.imaging.localise.rays`). The derivatives
of m in the marker's point are analytic for balls and cones (the chord's gradient, averaged over
a ray's cell at the silhouette), and so are those of a cone's sizes; the blur is linear and is
applied to the model and to every derivative column at once.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.ndimage import gaussian_filter

from conecal.errors import ConecalError
from conecal.imaging.localise.background import BACKGROUNDS, background_basis
from conecal.imaging.localise.ball import ball_chords_and_derivatives, k_model_ball
from conecal.imaging.localise.cone import cone_chords_and_derivatives, k_model_cone
from conecal.imaging.localise.engine import select_engine
from conecal.imaging.localise.kernels import k_attenuation, k_blur, k_residuals, others_chord
from conecal.imaging.localise.rays import k_levels, k_rays
from conecal.imaging.localise.window import k_reaching
from conecal.imaging.render import chord_cone, chord_sphere
from conecal.model.markers import Marker

__all__ = ["ShadowModel"]


class _Chords:
    """Chord lengths of one marker's rays and their derivatives, in numpy (the reference engine)."""

    def __init__(self, marker: Marker, F):
        self.kind = marker.kind
        self.R0, self.H0 = marker.radius_mm, marker.height_mm
        self.F = F

    def chords(self, d, C, R, H):
        if self.kind == "ball":
            return chord_sphere(self.F, d, C, R)
        return chord_cone(self.F, d, C, R, H)

    def chords_and_derivatives(self, d, C, R, H, V, size_cols, cell):
        """L (N,) and dL (N, k): along the 3-vectors of V (3, kv) then d/d radius_scale (d/d height_scale).

        ``cell`` (N,) is the width of each ray's sub-pixel cell in the object (for a ball's edge).
        """
        if self.kind == "ball":
            return ball_chords_and_derivatives(self.F, d, C, R, self.R0, V, size_cols, cell)
        return cone_chords_and_derivatives(self.F, d, C, R, H, self.R0, self.H0, V, size_cols, cell)


class ShadowModel:
    """The image model of a window: rays, background basis, blur; model and Jacobian of the parameters.

    Each pixel of the window (and of a margin around it for the blur) has ``level`` x ``level``
    sub-pixel rays at the offsets of :func:`conecal.imaging.render.patch_rays`: ``supersample``
    near an edge, as many as the pixel's curvature needs where the transmission is curved, one
    where it is smooth (:func:`~conecal.imaging.localise.rays.k_levels`).
    """

    def __init__(self, pose, det, marker, box, margin, supersample, background, others, blur_px, size_cols,
                 depth, engine="auto"):
        self.engine = select_engine(engine)
        self.pose, self.det, self.marker = pose, det, marker
        self.F = np.asarray(pose.source_mm, dtype=float)
        self.mk = _Chords(marker, self.F)
        r0, r1, c0, c1 = box
        self.box, self.margin = box, margin
        self.rows = np.arange(r0 - margin, r1 + margin + 1, dtype=float)
        self.cols = np.arange(c0 - margin, c1 + margin + 1, dtype=float)
        self.shape = (len(self.rows), len(self.cols))
        self.ss = int(supersample)
        u, v = np.asarray(pose.u_axis, dtype=float), np.asarray(pose.v_axis, dtype=float)
        self.er = -det.pitch_row * v  # 3D step of one row
        self.ec = det.pitch_col * u  # of one column
        self.Q00 = (np.asarray(pose.detector_origin_mm, dtype=float) - det.reference_px[1] * self.ec
                    - det.reference_px[0] * self.er)  # pixel (0, 0)
        rr, cc = np.meshgrid(self.rows, self.cols, indexing="ij")
        centre = ((r0 + r1) / 2, (c0 + c1) / 2)
        half = (max((r1 - r0) / 2, 1.0), max((c1 - c0) / 2, 1.0))
        self.phi = np.ascontiguousarray(
            background_basis(background, rr, cc, centre, half).reshape(rr.size, BACKGROUNDS[background]))
        self._phi_t = np.ascontiguousarray(self.phi.T)  # its columns, each contiguous
        self.blur = blur_px
        self.size_cols = size_cols
        self.one_scale = size_cols == "scale"  # a cone's radius and height by one factor
        # a pixel's width in the object at the marker (for the derivatives at a ball's edge)
        self.cell = min(det.pitch_row, det.pitch_col) * abs(depth)
        self.level = None
        self._kernels = {}
        self.others, self._oth = self._reaching(list(others))

    def _reaching(self, others):
        """The others whose shadows may reach the window's rays (the rest add nothing to the model), and
        their kinds, points, radii, heights and attenuation coefficients as arrays."""
        kinds = np.array([0 if mk.kind == "ball" else 1 for mk, _ in others], dtype=np.int64)
        pts = np.array([p for _, p in others], dtype=float).reshape(-1, 3)
        Rs, Hs = (np.array([getattr(mk, a) for mk, _ in others], dtype=float) for a in ("radius_mm", "height_mm"))
        if others:
            keep = k_reaching(self.Q00, self.er, self.ec, self.F, kinds, pts, Rs, Hs, self.rows[0] - 0.5,
                              self.rows[-1] + 0.5, self.cols[0] - 0.5, self.cols[-1] + 0.5)
            others = [o for o, k in zip(others, keep) if k]
            kinds, pts, Rs, Hs = kinds[keep], pts[keep], Rs[keep], Hs[keep]
        mus = np.array([mk.mu_per_mm for mk, _ in others], dtype=float)
        return others, (kinds, pts, Rs, Hs, mus)

    # rays ----------------------------------------------------------------------------------------
    def _dirs(self, r, c):
        Q = self.Q00 + r[:, None] * self.er + c[:, None] * self.ec
        d = Q - self.F
        return d / np.sqrt(np.einsum("ij,ij->i", d, d))[:, None]

    def _attenuation(self, r, c, C, R, H, with_marker=True):
        """mu L of the rays through detector positions (r, c): the fitted marker (optionally) and the others."""
        kinds, pts, Rs, Hs, mus = self._oth
        if with_marker:
            kinds = np.append(kinds, 0 if self.marker.kind == "ball" else 1)
            pts = np.vstack([pts, np.asarray(C, dtype=float)[None]])
            Rs, Hs, mus = np.append(Rs, R), np.append(Hs, H), np.append(mus, self.marker.mu_per_mm)
        if self.engine == "numba":
            out = np.empty(r.size)
            k_attenuation(np.ascontiguousarray(r), np.ascontiguousarray(c), self.Q00, self.er, self.ec, self.F,
                           kinds, pts, Rs, Hs, mus, out)
            return out
        d = self._dirs(r, c)
        others = [(Marker("ball" if k == 0 else "cone", Ri, Hi, mi), p) for k, p, Ri, Hi, mi in
                  zip(kinds, pts, Rs, Hs, mus)]
        return others_chord(self.F, d, others)

    def levels(self, C, R, H, tol, grow, near_only=False):
        """Sub-pixel rays per side for every pixel at this marker position (see :func:`k_levels`);
        ``near_only``: 1 for the pixels near a shadow, 0 elsewhere."""
        kinds, pts, Rs, Hs, mus = self._oth
        cone = self.marker.kind == "cone"
        C = np.asarray(C, dtype=float)
        if self.engine == "numba":
            return k_levels(self.rows, self.cols, self.Q00, self.er, self.ec, self.F, kinds, pts, Rs, Hs, mus,
                             cone, C, float(R), float(H), float(self.marker.mu_per_mm), float(grow), float(tol),
                             1 if near_only else self.ss)
        if near_only:
            return np.minimum(self.levels(C, R, H, tol, grow), 1)
        nr, nc = self.shape
        rk = np.concatenate([self.rows - 0.5, [self.rows[-1] + 0.5]])
        ck = np.concatenate([self.cols - 0.5, [self.cols[-1] + 0.5]])
        rr, cc = np.meshgrid(rk, ck, indexing="ij")
        rm, cm = np.meshgrid(self.rows, self.cols, indexing="ij")
        r = np.concatenate([rr.ravel(), rm.ravel()])
        c = np.concatenate([cc.ravel(), cm.ravel()])
        oth = self._attenuation(r, c, None, 0.0, 0.0, with_marker=False)
        d = self._dirs(r, c)
        L = self.mk.chords(d, C, R, H)
        if grow > 0:
            up = np.array([0.0, 0.0, grow]) if cone else np.zeros(3)
            Lg = self.mk.chords(d, C + up, R + grow, H + 2 * grow)
            Ls = self.mk.chords(d, C - up, max(R - grow, 1e-9 * R), max(H - 2 * grow, 1e-9 * H))
        else:
            Lg = Ls = L
        att = oth + self.marker.mu_per_mm * L
        in_g = (oth > 0) | (Lg > 0)
        in_s = (oth > 0) | (Ls > 0)
        T = np.exp(-att)
        nk = rr.size

        def split(v):
            k = v[:nk].reshape(nr + 1, nc + 1)
            return (k[:-1, :-1], k[:-1, 1:], k[1:, :-1], k[1:, 1:], v[nk:].reshape(nr, nc))

        g5, s5, t5 = split(in_g), split(in_s), split(T)
        any_g = np.any(g5, axis=0)
        crossing = any_g & ~np.all(s5, axis=0)
        e = np.abs(t5[4] - 0.25 * (t5[0] + t5[1] + t5[2] + t5[3]))
        curved = np.minimum(np.ceil(np.sqrt(e / tol)), self.ss).astype(np.int64)  # see k_pixel_levels
        lev = np.where(crossing, self.ss, np.where(e > tol, curved, 1))
        near = ndimage.binary_dilation(any_g, structure=np.ones((3, 3), dtype=bool))
        return np.where(near, lev, 0)

    def set_rays(self, level):
        """The rays of the pixels at these levels, grouped by pixel (``starts``)."""
        self.level = level
        self._fused = None
        # the core: the pixels with rays, and twice the margin around them (the blur's input)
        on_r, on_c = np.nonzero(level > 0)
        nr, nc = self.shape
        m = self.margin
        if on_r.size:
            i0, i1 = max(on_r.min() - 2 * m, 0), min(on_r.max() + 1 + 2 * m, nr)
            j0, j1 = max(on_c.min() - 2 * m, 0), min(on_c.max() + 1 + 2 * m, nc)
            self.core = (int(i0), int(i1), int(j0), int(j1)) if (i1 - i0 > 2 * m and j1 - j0 > 2 * m) else None
        else:
            self.core = None
        lev = level.ravel()
        cnt = lev * lev
        self.empty = np.nonzero(cnt == 0)[0]  # pixels without rays: T = 1 (no shadow reaches them)
        self.nonempty = np.nonzero(cnt > 0)[0]
        if self.engine == "numba":
            N = int(cnt.sum())
            self.r, self.c, self.w = np.empty(N), np.empty(N), np.empty(N)
            self.starts = np.empty(lev.size + 1, dtype=np.int64)
            k_rays(np.ascontiguousarray(level, dtype=np.int64), self.rows, self.cols, self.r, self.c, self.w,
                    self.starts)
            self.n_rays, self.d = N, None
            self.T_others = (np.exp(-self._attenuation(self.r, self.c, None, 0.0, 0.0, with_marker=False))
                             if self.others else None)
            self._ones = np.ones(N)
            return
        rm, cm = np.meshgrid(self.rows, self.cols, indexing="ij")
        starts = np.concatenate([[0], np.cumsum(cnt)]).astype(np.int64)
        N = int(starts[-1])
        r = np.empty(N)
        c = np.empty(N)
        w = np.empty(N)
        for n in np.unique(lev[lev > 0]):
            sel = np.nonzero(lev == n)[0]
            off = (np.arange(n) + 0.5) / n - 0.5
            dr, dc = np.repeat(off, n), np.tile(off, n)
            pos = starts[sel][:, None] + np.arange(n * n)[None, :]
            r[pos] = rm.ravel()[sel][:, None] + dr[None, :]
            c[pos] = cm.ravel()[sel][:, None] + dc[None, :]
            w[pos] = 1.0 / (n * n)
        self.r, self.c, self.w, self.starts, self.n_rays = r, c, w, starts, N
        self.d = self._dirs(r, c) if self.engine == "numpy" else None
        self.T_others = (np.exp(-self._attenuation(r, c, None, 0.0, 0.0, with_marker=False)) if self.others
                         else None)
        self._ones = np.ones(N)

    # model ---------------------------------------------------------------------------------------
    def _state(self, x, idx):
        """The marker's point, sizes and the derivative directions V of the parameters x."""
        row, col, s, ms = x[0], x[1], x[2], x[3]
        ball = self.marker.kind == "ball"
        rs = abs(x[idx["radius_scale"]]) if "radius_scale" in idx else 1.0
        hs = abs(x[idx["height_scale"]]) if "height_scale" in idx else (rs if ball or self.one_scale else 1.0)
        Qc = self.Q00 + row * self.er + col * self.ec
        V = np.empty((3, 3))
        V[:, 0] = s * self.er
        V[:, 1] = s * self.ec
        V[:, 2] = Qc - self.F
        return self.F + s * (Qc - self.F), self.mk.R0 * rs, self.mk.H0 * hs, V, self.marker.mu_per_mm * abs(ms)

    def _window(self, x, idx, base):
        """A (k, n_pix_ext): the model I0 b <T> and its derivatives before the blur (see k_model_ball)."""
        C, R, H, V, mu = self._state(x, idx)
        sgn = 1.0 if x[3] >= 0 else -1.0
        ball = self.marker.kind == "ball"
        n_size = (1 if ball else 2) if self.size_cols else 0
        kmu = 4 + n_size
        if self.engine == "numba":
            A = np.empty((kmu + 1, self.starts.size - 1))
            T_oth = self.T_others if self.T_others is not None else self._ones
            if ball:
                k_model_ball(self.r, self.c, self.w, self.starts, T_oth, self.Q00, self.er, self.ec, self.F, C, R,
                              self.mk.R0, V, mu, self.marker.mu_per_mm, sgn, n_size, self.cell, base, A)
            else:
                k_model_cone(self.r, self.c, self.w, self.starts, T_oth, self.Q00, self.er, self.ec, self.F, C, R,
                              H, self.mk.R0, self.mk.H0, V, mu, self.marker.mu_per_mm, sgn, n_size, self.cell,
                              base, A)
            return A
        L, dL = self.mk.chords_and_derivatives(self.d, C, R, H, V, self.size_cols, self.cell * np.sqrt(self.w))
        T = np.exp(-mu * L)
        if self.T_others is not None:
            T = T * self.T_others
        Tw = T * self.w
        cols = np.column_stack([Tw, -mu * Tw[:, None] * dL, -self.marker.mu_per_mm * L * Tw])
        P = np.zeros((self.starts.size - 1, cols.shape[1]))
        P[self.empty, 0] = 1.0
        if self.nonempty.size:
            P[self.nonempty] = np.add.reduceat(cols, self.starts[self.nonempty], axis=0)
        A = np.ascontiguousarray((base[:, None] * P).T)
        A[kmu] *= sgn
        return A

    def _blur(self, A, sigma):
        """Gaussian blur (scipy's kernel, truncated at 4 sigma) of (k, nr, nc), cropped by the margin."""
        m = self.margin
        if sigma <= 0:
            return A[:, m:A.shape[1] - m, m:A.shape[2] - m]
        if self.engine == "numba":
            kern = self._kernels.get(sigma)
            if kern is None:
                rad = int(4.0 * sigma + 0.5)
                if rad > m:
                    raise ConecalError(f"blur {sigma} px is too wide for the window's margin of {m} px")
                x = np.arange(-rad, rad + 1)
                kern = np.exp(-0.5 / (sigma * sigma) * x * x)
                kern /= kern.sum()
                self._kernels[sigma] = kern
            out = np.empty((A.shape[0], A.shape[1] - 2 * m, A.shape[2] - 2 * m))
            k_blur(np.ascontiguousarray(A), kern, m, out)
            return out
        A = gaussian_filter(A, (0, sigma, sigma), mode="nearest")
        return A[:, m:A.shape[1] - m, m:A.shape[2] - m]

    def _core(self, x, idx):
        """(blurred core (k, ., .), base of the box, blur sigma) at x; core None when no shadow is near."""
        a = x[idx["bg"]]
        # phi a column by column, not by a (multithreaded) BLAS product: see solver.sum_of_squares
        att = np.zeros(self.phi.shape[0])
        for k in range(a.size):
            att += a[k] * self._phi_t[k]
        base = x[4] * np.exp(-att)
        nr, nc = self.shape
        m = self.margin
        base_box = np.ascontiguousarray(base.reshape(nr, nc)[m:nr - m, m:nc - m]).ravel()
        b = self.blur if self.blur is not None else min(abs(x[idx["blur"]]), 2.0)
        if self.core is None:
            return None, base_box, b, None
        A = self._window(x, idx, base)
        i0, i1, j0, j1 = self.core
        Ac = A.reshape(A.shape[0], nr, nc)[:, i0:i1, j0:j1]
        return self._blur(Ac, b), base_box, b, Ac

    def _rowcol(self, idx, npar):
        """Parameter column of each row of the window's A (-1: none; the model row 0)."""
        n_size = (1 if self.marker.kind == "ball" else 2) if self.size_cols else 0
        rowcol = np.full(5 + n_size, -1, dtype=np.int64)
        rowcol[1:4] = (0, 1, 2)
        if n_size:
            rowcol[4] = idx["radius_scale"]
            if n_size == 2:
                rowcol[5] = idx["radius_scale"] if self.one_scale else idx["height_scale"]
        rowcol[4 + n_size] = 3
        return rowcol

    def residuals(self, x, idx, obs):
        """Pearson residuals r = (o - m) / sqrt(m) of the box and the normal equations of their
        Jacobian J (n_pix, n_params): r, H = J'J and g = J'r (of all parameters)."""
        if self.engine != "numba" or self.blur is None:
            mdl, J = self.evaluate(x, idx)
            o = obs.ravel()
            mm = np.maximum(mdl, 1.0)
            sq = np.sqrt(mm)
            r = (o - mdl) / sq
            # d/dm of (o - m) / sqrt(m) = -(o + m) / (2 m^1.5)
            fac = np.where(mdl > 1.0, -(o + mdl) / (2.0 * mm * sq), -1.0 / sq)
            J = J * fac[:, None]
            return r, J.T @ J, J.T @ r
        Mc, base_box, _, _ = self._core(x, idx)
        if self._fused is None or self._fused[0] != len(x):
            nr, nc = self.shape
            m = self.margin
            nbg = self.phi.shape[1]
            phi_box = np.ascontiguousarray(self.phi.reshape(nr, nc, nbg)[m:nr - m, m:nc - m].reshape(
                (nr - 2 * m) * (nc - 2 * m), nbg))
            self._fused = (len(x), self._rowcol(idx, len(x)), phi_box)
        _, rowcol, phi_box = self._fused
        colsign = np.ones(len(x))
        for name in ("radius_scale", "height_scale"):
            if name in idx and x[idx[name]] < 0:
                colsign[idx[name]] = -1.0
        if Mc is None:
            Mc, i0, j0 = np.zeros((rowcol.size, 0, 0)), 0, 0
        else:
            i0, j0 = self.core[0], self.core[2]
        r = np.empty(obs.size)
        H = np.empty((len(x), len(x)))
        g = np.empty(len(x))
        nbg = phi_box.shape[1]
        io = idx.get("offset")
        off = np.ascontiguousarray(x[io], dtype=float) if io is not None else np.zeros(1)
        k_residuals(Mc, i0, j0, base_box, phi_box, np.ascontiguousarray(obs), float(x[4]), rowcol, colsign, 4,
                     5 if nbg else 0, off, int(io[0]) if io is not None else -1, r, H, g)
        return r, H, g

    def _additive(self, x, idx):
        """The additive part (a constant, or a plane in the window's u, v) of each box pixel, in I0."""
        io = idx["offset"]
        a = np.full(self.phi.shape[0], float(x[io[0]]))
        if io.size == 3:
            a = a + x[io[1]] * self.phi[:, 0] + x[io[2]] * self.phi[:, 1]
        nr, nc = self.shape
        m = self.margin
        return a.reshape(nr, nc)[m:nr - m, m:nc - m].ravel()

    def evaluate(self, x, idx, want_jac=True):
        """Model of the box (flattened) and, unless want_jac is False, its Jacobian (n_pix, n_params).

        Outside the core (farther than the blur from every pixel with rays) the model is I0 b;
        the background's derivatives are -phi_k m (see :func:`k_residuals`); a fitted
        ``offset`` adds offset I0 to every pixel.
        """
        Mc, base_box, b, Ac = self._core(x, idx)
        nr, nc = self.shape
        m = self.margin
        nbr, nbc = nr - 2 * m, nc - 2 * m
        shadow = base_box.reshape(nbr, nbc).copy()
        if Mc is not None:
            i0, j0 = self.core[0], self.core[2]
            shadow[i0:i0 + Mc.shape[1], j0:j0 + Mc.shape[2]] = Mc[0]
        shadow = shadow.ravel()
        model = shadow + x[4] * self._additive(x, idx) if "offset" in idx else shadow
        if not want_jac:
            return model, None
        J = np.zeros((len(x), nbr, nbc))
        if Mc is not None:
            sl = (slice(i0, i0 + Mc.shape[1]), slice(j0, j0 + Mc.shape[2]))
            for k, c in enumerate(self._rowcol(idx, len(x))):
                if c >= 0:
                    J[c][sl] += Mc[k]
            if "blur" in idx:
                h = 1e-3
                lo = max(b - h, 0.0)
                J[idx["blur"]][sl] = ((self._blur(Ac[:1], b + h) - self._blur(Ac[:1], lo))[0] / (b + h - lo)
                                      * (1.0 if x[idx["blur"]] >= 0 else -1.0))
        J = J.reshape(len(x), -1)
        for name in ("radius_scale", "height_scale"):
            if name in idx and x[idx[name]] < 0:
                J[idx[name]] *= -1.0
        J[4] = model / x[4]
        nbg = self.phi.shape[1]
        if "offset" in idx:
            io = idx["offset"]
            J[io[0]] = x[4]
            if io.size == 3:
                phi_box = self.phi.reshape(nr, nc, nbg)[m:nr - m, m:nc - m].reshape(-1, nbg)
                J[io[1]] = x[4] * phi_box[:, 0]
                J[io[2]] = x[4] * phi_box[:, 1]
        if nbg:
            phi_box = self.phi.reshape(nr, nc, nbg)[m:nr - m, m:nc - m].reshape(-1, nbg)
            J[idx["bg"]] = -phi_box.T * shadow
        return model, J.T
