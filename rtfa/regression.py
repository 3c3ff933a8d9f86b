"""The linear regression y = I - A = h . x of the Frazin model (paper Eqs. 1 and 3-8).

With E = E_0 + i sum_k a_k E_k (first order in the NCPA phi_u = sum_k a_k psi_k):

- ``form="complex"`` is exactly the paper's system: x = [u^2; a; a*; {a_k* a_l}], 1 + 2K + K^2
  complex unknowns, h = [i_p, conj(b_k), b_k, C_kl] with b_k = -i E_0 conj(E_k) and
  C_kl = conj(E_k) E_l. Re(a) is the phase, -Im(a) the log-amplitude.
- ``form="phase"`` is its real, phase-only reduction: x = [u^2; a_k; a_k a_l (k <= l)],
  1 + K + K(K+1)/2 real unknowns, h = [i_p, 2 Re(i conj(E_0) E_k), (2 - d_kl) Re(conj(E_k) E_l)].
- ``quadratic=False`` drops the product block; ``second_order=True`` (phase form) keeps the
  -phi_u^2/2 field term, which adds -(2 - d_kl) Re(conj(E_0) E_kl), E_kl = Cc{P e^{i phi_r} psi_k psi_l},
  to the product columns (same unknowns).
- ``planet=None`` is the RTFA (paper Eq. 8): no i_p column, no u^2.

The solvers work in real arithmetic. With y real, the complex form's least-squares (and
minimum-norm) solution is exactly conjugate-symmetric (x_a* = conj(x_a), x_lk = conj(x_kl),
u^2 real: conjugating the system and swapping the paired columns leaves it unchanged), so it is
solved in its real parameterisation x_r = [u^2; Re a; Im a; products], the product block holding
Re x_kl at pair (k, l) and Im x_kl at pair (l, k) for k < l and x_kk at (k, k), with the rows
h_r of :meth:`RegressionForm.real_rows` (h . x = h_r . x_r); :meth:`RegressionForm.from_real`
maps x_r back to the paper's x. Same unknown count, a real Gram instead of a complex one.
"""

from __future__ import annotations

import numpy as np

FORMS = ("phase", "complex")


class RegressionForm:
    """Column layout of h and the modulator stack it needs; forms the rows from the fields.

    Parameters
    ----------
    n_modes : K, the number of search modes.
    form : "phase" or "complex".
    planet : True when the FA's planet column u^2 i_p is modelled.
    quadratic : keep the product unknowns.
    second_order : keep the second-order field term (phase form only).

    Attributes
    ----------
    n_unknowns : length of x.
    planet_column, linear_columns, conjugate_columns, product_columns : indices into x.
    products : (n_products, 2) mode index pairs (k, l) of the product unknowns.
    dtype : the dtype of :meth:`rows`, float64 (phase form) or complex128 (complex form);
        :meth:`real_rows`, what the solvers use, are float64 in both forms.
    """

    def __init__(self, n_modes: int, form: str = "phase", planet: bool = False, quadratic: bool = True,
                 second_order: bool = False):
        if form not in FORMS:
            raise ValueError(f"form must be one of {FORMS}, got {form!r}")
        if second_order and form != "phase":
            raise ValueError("second_order=True needs form='phase': the -phi_u^2/2 term gives products "
                             "a_k a_l that do not fit the complex form's a_k* a_l unknowns")
        if second_order and not quadratic:
            raise ValueError("second_order=True needs quadratic=True (it modifies the product columns)")
        k = int(n_modes)
        self.n_modes, self.form, self.planet = k, form, bool(planet)
        self.quadratic, self.second_order = bool(quadratic), bool(second_order)
        if form == "phase":
            pairs = np.array(np.triu_indices(k)).T if quadratic else np.empty((0, 2), int)
        else:
            pairs = np.array(np.indices((k, k)).reshape(2, -1)).T if quadratic else np.empty((0, 2), int)
        self.products = pairs
        start = 1 if self.planet else 0
        self.planet_column = 0 if self.planet else None
        self.linear_columns = np.arange(start, start + k)
        start += k
        if form == "complex":
            self.conjugate_columns = np.arange(start, start + k)
            start += k
        else:
            self.conjugate_columns = None
        self.product_columns = np.arange(start, start + len(pairs))
        self.n_unknowns = start + len(pairs)
        self._linear = slice(self.linear_columns[0], self.linear_columns[-1] + 1)
        self._conjugate = None if self.conjugate_columns is None else slice(self._linear.stop, self._linear.stop + k)
        self._quadratic = slice(self.n_unknowns - len(pairs), self.n_unknowns)
        # Field stack layout: [E_0, E_1..E_K, (E_planet), (E_kl for the second-order term)].
        self.planet_field = k + 1 if self.planet else None
        self._second_fields = np.arange(k + 1 + self.planet, k + 1 + self.planet + len(pairs))
        self._weights = np.where(pairs[:, 0] == pairs[:, 1], 1.0, 2.0)  # 2 - d_kl
        self.dtype = np.float64 if form == "phase" else np.complex128
        # (n, 2) real_rows columns that come from one complex pair (Re a_k, Im a_k) and
        # (Re x_kl, Im x_kl), k < l: equilibrated with a common scale, the real system's norm is
        # the complex one's (the same minimum-norm solution when underdetermined)
        if form == "complex":
            upper = pairs[:, 0] < pairs[:, 1]
            mirror = pairs[upper, 1] * k + pairs[upper, 0]    # pair (l, k) is consecutive planes
            self.real_pairs = np.concatenate([
                np.stack([self.linear_columns, self.conjugate_columns], axis=1),
                np.stack([self.product_columns[upper], self.product_columns[mirror]], axis=1)])
        else:
            self.real_pairs = np.empty((0, 2), int)

    def modulators(self, basis: np.ndarray, planet_tilt: np.ndarray | None) -> np.ndarray:
        """(F, N, N) pupil modulators for :class:`rtfa.fields.FieldStack` in the layout above."""
        stack = [np.ones_like(basis[0]), *basis]
        if self.planet:
            stack.append(planet_tilt)
        if self.second_order:
            stack.extend(basis[k] * basis[l] for k, l in self.products)
        return np.stack(stack).astype(np.complex128)

    def rows(self, fields: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Rows h, unknown-major (n_unknowns, ...), photons per unit unknown, of frames whose
        fields (F, ...) (sqrt photons, the stack layout above on the first axis) are given;
        written into ``out`` (of ``dtype``: real for the phase form, complex for the complex
        form) if given. Every block is a run of whole planes; products go one mode k at a time
        (the pairs (k, l >= k), or (k, all l), are consecutive planes)."""
        fields = np.asarray(fields)
        if out is None:
            out = np.empty((self.n_unknowns,) + fields.shape[1:], self.dtype)
        k = self.n_modes
        if self.planet:
            planet = fields[self.planet_field]
            out[self.planet_column] = planet.real**2 + planet.imag**2
        if self.form == "complex":
            # i conj(E_0) E_k is conj(b_k); its conjugate b_k multiplies a*. C_kl = conj(E_k) E_l.
            modes = fields[1 : k + 1]
            np.multiply(modes, 1j * np.conj(fields[0]), out=out[self._linear])
            np.conjugate(out[self._linear], out=out[self._conjugate])
            if not self.quadratic:
                return out
            for j in range(k):
                first = self._quadratic.start + j * k
                np.multiply(np.conj(modes[j]), modes, out=out[first : first + k])
            return out
        re, im = self._phase_linear_rows(fields, out)
        if not self.quadratic:
            return out
        # (2 - d_kl) Re(conj(E_k) E_l) = (2 - d_kl) (Re E_k Re E_l + Im E_k Im E_l), k <= l: mode
        # k's run of pairs (k, l >= k) is Re E_k (2 Re E_l) + Im E_k (2 Im E_l), its first
        # (diagonal, l = k) plane then halved.
        products = out[self._quadratic]
        doubled_re, doubled_im = 2.0 * re[1 : k + 1], 2.0 * im[1 : k + 1]
        scratch = np.empty_like(doubled_re)
        first = 0
        for j in range(k):
            run, extra = products[first : first + k - j], scratch[: k - j]
            np.multiply(re[1 + j], doubled_re[j:], out=run)
            np.multiply(im[1 + j], doubled_im[j:], out=extra)
            run += extra
            run[0] *= 0.5
            first += k - j
        if self.second_order:
            second = fields[self._second_fields]  # E_kl, the pairs' order
            cross = re[0] * second.real + im[0] * second.imag  # Re(conj(E_0) E_kl)
            cross *= self._weights.reshape((-1,) + (1,) * (cross.ndim - 1))
            products -= cross
        return out

    def _phase_linear_rows(self, fields: np.ndarray, out: np.ndarray):
        """Write 2 Re(i conj(E_0) E_k) = -2 (Re E_0 Im E_k - Im E_0 Re E_k) into the linear
        block of ``out``; returns the fields' real and imaginary parts (contiguous)."""
        k = self.n_modes
        re, im = np.ascontiguousarray(fields.real), np.ascontiguousarray(fields.imag)
        linear = out[self._linear]
        np.multiply(im[1 : k + 1], re[0], out=linear)
        linear -= re[1 : k + 1] * im[0]
        linear *= -2.0
        return re, im

    def real_rows(self, fields: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Rows h_r (n_unknowns, ...) float64 of the real parameterisation x_r (module docstring)
        of frames whose fields (F, ...) are given, written into ``out`` if given: the phase
        form's :meth:`rows`; for the complex form, with h_k = i conj(E_0) E_k and
        C_kl = conj(E_k) E_l, [|E_p|^2, 2 Re h_k, -2 Im h_k, products] where pair (k, l) holds
        2 Re C_kl (k < l), |E_k|^2 (k = l) or 2 Im C_kl = -2 Im C_lk (k > l, the row of Im x_lk)."""
        if self.form == "phase":
            return self.rows(fields, out)
        fields = np.asarray(fields)
        if out is None:
            out = np.empty((self.n_unknowns,) + fields.shape[1:])
        k = self.n_modes
        if self.planet:
            planet = fields[self.planet_field]
            out[self.planet_column] = planet.real**2 + planet.imag**2
        re, im = self._phase_linear_rows(fields, out)     # 2 Re h_k: Re a's rows
        # -2 Im h_k = -2 (Re E_0 Re E_k + Im E_0 Im E_k): Im a's rows
        imaginary_part = out[self._conjugate]
        np.multiply(re[1 : k + 1], re[0], out=imaginary_part)
        imaginary_part += im[1 : k + 1] * im[0]
        imaginary_part *= -2.0
        if not self.quadratic:
            return out
        # mode j's run of pairs (j, l): l >= j: Re E_j (2 Re E_l) + Im E_j (2 Im E_l), halved at
        # l = j; l < j: Re E_j (2 Im E_l) - Im E_j (2 Re E_l) = 2 Im C_jl = -2 Im C_lj (Im x_lj's).
        products = out[self._quadratic]
        doubled_re, doubled_im = 2.0 * re[1 : k + 1], 2.0 * im[1 : k + 1]
        scratch = np.empty_like(doubled_re)
        for j in range(k):
            run = products[j * k : (j + 1) * k]
            np.multiply(re[1 + j], doubled_re[j:], out=run[j:])
            np.multiply(im[1 + j], doubled_im[j:], out=scratch[j:])
            run[j:] += scratch[j:]
            run[j] *= 0.5
            np.multiply(re[1 + j], doubled_im[:j], out=run[:j])
            np.multiply(im[1 + j], doubled_re[:j], out=scratch[:j])
            run[:j] -= scratch[:j]
        return out

    def from_real(self, x_real: np.ndarray) -> np.ndarray:
        """The paper's unknowns x (..., n_unknowns) of real-parameterisation ones x_r (module
        docstring): the same array for the phase form, complex128 for the complex form."""
        if self.form == "phase":
            return x_real
        x = x_real.astype(np.complex128)
        a = x_real[..., self._linear] + 1j * x_real[..., self._conjugate]
        x[..., self._linear] = a
        x[..., self._conjugate] = np.conj(a)
        if self.quadratic:
            k = self.n_modes
            stored = x_real[..., self._quadratic].reshape(x_real.shape[:-1] + (k, k))
            upper = np.triu(np.ones((k, k), bool), 1)
            mirrored = np.swapaxes(stored, -1, -2)
            real = np.where(upper, stored, mirrored)          # Re x_kl = Re x_lk: pair (min, max)
            imaginary = np.where(upper, mirrored, 0.0)          # Im x_kl (k < l): pair (l, k)
            imaginary = imaginary - np.swapaxes(imaginary, -1, -2)  # Im x_lk = -Im x_kl
            x[..., self._quadratic] = (real + 1j * imaginary).reshape(x_real.shape[:-1] + (k * k,))
        return x

    def min_frames(self, method: str, n_pixels: int) -> int:
        """Fewest frames a solver needs: PL/AL are minimum-norm (any T >= 1); the joint solve
        needs at least as many equations as unknowns (common x plus one u^2 per pixel)."""
        if method in ("PL", "AL"):
            return 1
        common = self.n_unknowns - self.planet
        return int(np.ceil(common / n_pixels)) + self.planet
