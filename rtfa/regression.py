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
"""

from __future__ import annotations

import numpy as np

FORMS = ("phase", "complex")


class RegressionForm:
    """Column layout of h and the modulator stack it needs; builds one frame's rows.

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
        self.dtype = np.float32 if form == "phase" else np.complex64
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
        self._weights = np.where(pairs[:, 0] == pairs[:, 1], 1.0, 2.0).astype(np.float32)[:, None]  # 2 - d_kl
        # Rows of fill's split buffer holding (2 - d_kl) [Re E_l | Im E_l]: l, or l + K (doubled).
        self._weighted_right = pairs[:, 1] + k * (pairs[:, 0] != pairs[:, 1])

    def modulators(self, basis: np.ndarray, planet_tilt: np.ndarray | None) -> np.ndarray:
        """(F, N, N) pupil modulators for :class:`rtfa.fields.FieldStack` in the layout above."""
        stack = [np.ones_like(basis[0]), *basis]
        if self.planet:
            stack.append(planet_tilt)
        if self.second_order:
            stack.extend(basis[k] * basis[l] for k, l in self.products)
        return np.stack(stack).astype(np.complex128)

    def allocate(self, n_pixels: int) -> dict:
        """Scratch buffers for :meth:`fill` and their views (made once per accumulator)."""
        k, n_p = self.n_modes, len(self.products)
        split = np.empty((2 * k, 2 * n_pixels), np.float32)  # [Re E_k | Im E_k], then twice that
        left = np.empty((n_p, 2 * n_pixels), np.float32)
        return {
            "split": split, "split_re": split[:k, :n_pixels], "split_im": split[:k, n_pixels:],
            "split_single": split[:k], "split_double": split[k:],
            "left": left, "left_re": left[:, :n_pixels], "left_im": left[:, n_pixels:],
            "right": np.empty((n_p, 2 * n_pixels), np.float32),
            "probe": np.empty(n_pixels, np.complex64),
            "cross": np.empty((k, n_pixels), np.complex64),
            "second": np.empty((n_p, n_pixels), np.complex64),
        }

    def fill(self, fields: np.ndarray, out: np.ndarray, scratch: dict) -> None:
        """Write one frame's rows h, unknown-major (n_unknowns, n_pixels), into ``out`` from the
        fields (F, n_pixels): every block is a run of whole contiguous rows, no transposes."""
        k = self.n_modes
        e0, modes = fields[0], fields[1 : k + 1]
        if self.planet:
            planet = fields[self.planet_field]
            row = out[self.planet_column]
            np.multiply(planet.real, planet.real, out=row, casting="same_kind")
            row += planet.imag * planet.imag
        cross, probe = scratch["cross"], scratch["probe"]
        if self.form == "phase":
            # 2 Re(i conj(E_0) E_k) = Re((2i conj(E_0)) E_k)
            np.multiply(np.conj(e0, out=probe), 2j, out=probe)
            np.multiply(modes, probe, out=cross)
            np.copyto(out[self._linear], cross.real)
        else:
            # i conj(E_0) E_k is conj(b_k); its conjugate b_k multiplies a*.
            linear = out[self._linear]
            np.multiply(np.conj(e0, out=probe), 1j, out=probe)
            np.multiply(modes, probe, out=linear)
            np.conjugate(linear, out=out[self._conjugate])
        if not self.quadratic:
            return
        if self.form == "complex":
            # C_kl = conj(E_k) E_l for all (k, l), row-major over (k, l).
            np.multiply(np.conj(modes)[:, np.newaxis, :], modes[np.newaxis, :, :],
                        out=out[self._quadratic].reshape(k, k, -1))
            return
        # (2 - d_kl) Re(conj(E_k) E_l) = (2 - d_kl) (Re E_k Re E_l + Im E_k Im E_l) for the (k <= l)
        # pairs: gather the pairs' rows of [Re | Im] (the right factor from the doubled copy where
        # k != l), multiply, fold the halves straight into the output rows.
        left = scratch["left"]
        np.copyto(scratch["split_re"], modes.real)
        np.copyto(scratch["split_im"], modes.imag)
        np.multiply(scratch["split_single"], 2.0, out=scratch["split_double"])
        np.take(scratch["split"], self.products[:, 0], axis=0, out=left, mode="clip")
        np.take(scratch["split"], self._weighted_right, axis=0, out=scratch["right"], mode="clip")
        np.multiply(left, scratch["right"], out=left)
        products = out[self._quadratic]
        np.add(scratch["left_re"], scratch["left_im"], out=products)
        if self.second_order:
            second = scratch["second"]
            np.take(fields, self._second_fields, axis=0, out=second, mode="clip")
            second *= np.conj(e0)  # conj(E_0) E_kl
            np.multiply(second.real, self._weights, out=scratch["left_re"])
            products -= scratch["left_re"]

    def min_frames(self, method: str, n_pixels: int) -> int:
        """Fewest frames a solver needs: PL/AL are minimum-norm (any T >= 1); the joint solve
        needs at least as many equations as unknowns (common x plus one u^2 per pixel)."""
        if method in ("PL", "AL"):
            return 1
        common = self.n_unknowns - self.planet
        return int(np.ceil(common / n_pixels)) + self.planet
