"""The shared optics helpers checked against HCIPy, an independent implementation."""

import hcipy
import numpy as np
import pytest

from rtfa import optics

N, D = 64, 8.0


@pytest.fixture(scope="module")
def grid():
    return optics.PupilGrid(N, D)


@pytest.fixture(scope="module")
def hgrid():
    return hcipy.make_pupil_grid(N, D)


@pytest.fixture(scope="module")
def pupil(grid):
    return optics.circular_aperture(grid)


def as_map(field):
    return np.asarray(field).reshape(N, N)


def test_grid_is_cell_centred_like_hcipy(grid, hgrid):
    np.testing.assert_allclose(grid.x.ravel(), hgrid.x, atol=1e-12)
    np.testing.assert_allclose(grid.y.ravel(), hgrid.y, atol=1e-12)


@pytest.mark.parametrize("obstruction,spiders,width", [(0.0, 0, 0.0), (0.14, 4, 0.1), (0.3, 3, 0.2)])
def test_aperture_grey_edges_match_hcipy(grid, hgrid, obstruction, spiders, width):
    ours = optics.circular_aperture(grid, obstruction=obstruction, spiders=spiders, spider_width=width)
    if obstruction == 0 and spiders == 0:
        gen = hcipy.make_circular_aperture(D)
    else:
        gen = hcipy.make_obstructed_circular_aperture(D, obstruction, spiders, width)
    theirs = as_map(hcipy.evaluate_supersampled(gen, hgrid, 8))
    np.testing.assert_allclose(ours, theirs, atol=1e-12)
    assert 0 < ours.min() + 1 and ours.max() == 1.0
    assert np.any((ours > 0) & (ours < 1)), "edges must be grey"


@pytest.mark.parametrize("j", [1, 2, 3, 4, 7, 11, 22, 38, 43, 44, 45, 46, 50, 66])
def test_zernike_matches_hcipy(grid, hgrid, j):
    theirs = as_map(hcipy.make_zernike_basis(1, D, hgrid, starting_mode=j)[0])
    np.testing.assert_allclose(optics.zernike(grid, j), theirs, atol=1e-10)


def test_noll_indices_of_the_paper():
    assert [optics.noll_to_nm(j) for j in (43, 44, 45, 46)] == [(8, -6), (8, 8), (8, -8), (9, 1)]


def test_zernike_is_unit_rms_on_a_fine_circle():
    fine = optics.PupilGrid(512, 1.0)
    inside = fine.r < 0.5
    for j in (4, 43, 46):
        z = optics.zernike(fine, j)
        assert np.sqrt(np.mean(z[inside] ** 2)) == pytest.approx(1.0, abs=0.01)


def test_fourier_mode_speckle_position_and_rms():
    fine = optics.PupilGrid(256, 1.0)
    inside = fine.r < 0.5
    mode = optics.fourier_mode(fine, 3.5, 0.0, "cos")
    assert np.sqrt(np.mean(mode[inside] ** 2)) == pytest.approx(1.0, abs=0.02)
    pupil = inside.astype(float)
    mft = optics.MatrixFourierTransform(fine, (33, 33), (16, 16), 4.0)
    cor = optics.PerfectCoronagraph(pupil, 2, fine)
    a = 0.05
    image = np.abs(mft.forward(cor.forward(pupil * np.exp(1j * a * mode)))) ** 2
    row, col = np.unravel_index(np.argmax(image), image.shape)
    assert row == 16 and abs(col - 16) == 14  # 3.5 lambda/D at 4 px per lambda/D
    # i a sqrt(2) cos splits into two speckles of a^2/2 of the light each; a peak pixel holds the
    # pi/(4 q^2) fraction of a speckle.
    peak = image.max() / np.sum(pupil**2)
    assert peak == pytest.approx(a**2 / 2 * np.pi / (4 * 4.0**2), rel=0.05)


def test_mft_photometry_and_peak_fraction(grid, pupil):
    q = 2.0
    photons = 4.0e11
    field = pupil * np.sqrt(photons / np.sum(pupil**2))
    mft = optics.MatrixFourierTransform(grid, (256, 256), (128, 128), q)
    image = np.abs(mft.forward(field)) ** 2
    assert image.max() / photons == pytest.approx(np.pi / (4 * q**2), rel=0.01)
    # The full M = N*q plane holds every photon (Parseval).
    full = optics.MatrixFourierTransform(grid, (128, 128), (64, 64), q)
    assert np.sum(np.abs(full.forward(field)) ** 2) == pytest.approx(photons, rel=1e-9)


def test_mft_matches_hcipy_fraunhofer(grid, hgrid, pupil):
    rng = np.random.default_rng(1)
    phase = 0.3 * rng.standard_normal((N, N))
    q, num_airy = 2, 16
    fgrid = hcipy.make_focal_grid(q, num_airy, spatial_resolution=1.0)  # angles in lambda/D
    prop = hcipy.FraunhoferPropagator(hgrid, fgrid, focal_length=D)  # lambda f / D = 1
    wf = hcipy.Wavefront(hcipy.Field((pupil * np.exp(1j * phase)).ravel(), hgrid), wavelength=1.0)
    # HCIPy's power is |E|^2 times the grid weight; make that photons in the pupil.
    theirs = prop.forward(wf)
    theirs_power = np.asarray(theirs.power).reshape(2 * q * num_airy, -1)
    # HCIPy's even-sized focal grid runs from -num_airy to num_airy - 1/q: the axis is pixel (32, 32).
    mft = optics.MatrixFourierTransform(grid, theirs_power.shape, (q * num_airy, q * num_airy), q)
    ours = np.abs(mft.forward(pupil * np.exp(1j * phase))) ** 2 * float(np.mean(hgrid.weights))
    np.testing.assert_allclose(ours, theirs_power, rtol=1e-8, atol=1e-12 * ours.max())


def test_pupil_tilt_moves_the_image_in_the_documented_direction(grid, pupil):
    mft = optics.MatrixFourierTransform(grid, (33, 33), (16, 16), 2.0)
    tilt = np.exp(2j * np.pi * (3.0 * grid.x + -2.0 * grid.y) / D)  # +3 lambda/D in x, -2 in y
    image = np.abs(mft.forward(pupil * tilt)) ** 2
    assert np.unravel_index(np.argmax(image), image.shape) == (16 - 4, 16 + 6)


@pytest.mark.parametrize("order", [2, 4, 6])
def test_perfect_coronagraph_matches_hcipy(grid, hgrid, pupil, order):
    rng = np.random.default_rng(order)
    phase = 0.2 * rng.standard_normal((N, N)) + 0.5 * optics.zernike(grid, 2)
    field = pupil * np.exp(1j * phase)
    theirs = hcipy.PerfectCoronagraph(hcipy.Field(pupil.ravel(), hgrid), order=order)
    wf = hcipy.Wavefront(hcipy.Field(field.ravel(), hgrid))
    expected = as_map(theirs.forward(wf).electric_field)
    cor = optics.PerfectCoronagraph(pupil, order, grid)
    np.testing.assert_allclose(cor.forward(field), expected, atol=1e-9)


def test_order_two_is_the_cavarroc_projection(pupil):
    rng = np.random.default_rng(3)
    g = pupil * np.exp(1j * 0.1 * rng.standard_normal(pupil.shape))
    expected = g - pupil * np.vdot(pupil, g) / np.vdot(pupil, pupil)
    np.testing.assert_allclose(optics.PerfectCoronagraph(pupil, 2).forward(g), expected, atol=1e-12)


def test_coronagraph_removes_the_unaberrated_star_and_is_linear(grid, pupil):
    cor = optics.PerfectCoronagraph(pupil, 4, grid)
    assert np.max(np.abs(cor.forward(pupil.astype(complex)))) < 1e-12
    tilt = pupil * grid.x
    assert np.max(np.abs(cor.forward(tilt + 0j))) < 1e-12
    rng = np.random.default_rng(4)
    a, b = rng.standard_normal((2, N, N)) + 1j * rng.standard_normal((2, N, N))
    np.testing.assert_allclose(cor.forward(2 * a - 3j * b), 2 * cor.forward(a) - 3j * cor.forward(b), atol=1e-10)


def test_off_axis_throughput_of_order_two(grid):
    from scipy.special import j1

    fine = optics.PupilGrid(256, 1.0)
    pupil = optics.circular_aperture(fine)
    cor = optics.PerfectCoronagraph(pupil, 2, fine)
    for s in (0.5, 1.0, 3.0):
        g = pupil * np.exp(2j * np.pi * s * fine.x)
        throughput = np.sum(np.abs(cor.forward(g)) ** 2) / np.sum(np.abs(g) ** 2)
        x = np.pi * s
        assert throughput == pytest.approx(1 - (2 * j1(x) / x) ** 2, abs=0.005)


def test_coronagraphic_imager_is_mft_of_coronagraph(grid, pupil):
    rng = np.random.default_rng(5)
    fields = pupil * np.exp(1j * 0.2 * rng.standard_normal((3, N, N)))
    cor = optics.PerfectCoronagraph(pupil, 2, grid)
    mft = optics.MatrixFourierTransform(grid, (13, 13), (6.0, -1.0), 2.0)
    imager = optics.CoronagraphicImager(cor, mft)
    np.testing.assert_allclose(imager.forward(fields), mft.forward(cor.forward(fields)), atol=1e-9)


def test_strehl_matches_hcipy(grid, hgrid, pupil):
    from hcipy.metrics import get_strehl_from_pupil

    phase = 0.4 * optics.zernike(grid, 5) + 0.2 * optics.zernike(grid, 12)
    ref = hcipy.Field(pupil.ravel().astype(complex), hgrid)
    aberrated = hcipy.Field((pupil * np.exp(1j * phase)).ravel(), hgrid)
    assert optics.strehl_from_pupil(phase, pupil) == pytest.approx(get_strehl_from_pupil(aberrated, ref), rel=1e-10)


def test_bad_inputs_name_the_problem(pupil):
    with pytest.raises(ValueError, match="order must be 2, 4 or 6, got 3"):
        optics.PerfectCoronagraph(pupil, 3)
    with pytest.raises(ValueError, match=r"basis must have shape \(K, 64, 64\).*\(4, 32, 32\)"):
        optics.check_basis(np.zeros((4, 32, 32)), (64, 64))
    with pytest.raises(ValueError, match="Noll index"):
        optics.noll_to_nm(0)
    with pytest.raises(ValueError, match="wavelength must be positive"):
        optics.wavenumber(-1e-6)


def test_dm_sign_cancels_ncpa():
    wavelength = 1.6e-6
    ncpa = np.array([0.1, -0.05])
    dm_opd = optics.opd_from_phase(ncpa, wavelength)
    np.testing.assert_allclose(ncpa + optics.DM_SIGN * optics.phase_from_opd(dm_opd, wavelength), 0, atol=1e-15)
