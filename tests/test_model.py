"""Each paper equation against values worked by hand from Table I parameters."""

import math

import numpy as np
import pytest

from physical import model

# Table I
FC, B, P_DBM, N0_DBM, V, E_WH = 2e9, 1e6, 23.0, -174.0, 20.0, 100.0
C1, C2 = 9.26e-4, 2250.0


def test_free_space_path_loss_at_100m():
    # 4*pi*f_c*d/c = 4*pi*2e9*100 / 299792458 = 8383.4 ; 20*log10(8383.4) = 20*3.92342 = 78.468 dB
    assert model.path_loss_db(100.0, FC, 0.0) == pytest.approx(78.468, abs=1e-3)
    # the excess loss zeta adds in dB
    assert model.path_loss_db(100.0, FC, 20.0) == pytest.approx(98.468, abs=1e-3)


def test_snr_uses_power_ratio_by_default():
    # P = 23 dBm, N0 B = -174 + 60 = -114 dBm, h = 98.468 dB -> 23 + 114 - 98.468 = 38.532 dB
    p = model.dbm_to_watt(P_DBM)
    n0 = model.dbm_to_watt(N0_DBM)
    g = model.snr(p, n0, B, 98.468)
    assert 10 * math.log10(g) == pytest.approx(38.532, abs=1e-3)
    # the paper's literal 10^(h/20) halves the loss in dB: 137 - 49.234 = 87.766 dB
    g_lit = model.snr(p, n0, B, 98.468, power_ratio=False)
    assert 10 * math.log10(g_lit) == pytest.approx(87.766, abs=1e-3)


def test_los_probability_al_hourani_urban():
    # theta = 30 deg: 1 / (1 + 9.61 exp(-0.16 (30 - 9.61))) = 1 / (1 + 9.61 * 0.038302) = 0.73094
    assert model.los_probability(30.0, 9.61, 0.16) == pytest.approx(0.73094, abs=1e-4)
    # literal form without the shift: 1 / (1 + 9.61 exp(-4.8)) = 1 / (1 + 9.61 * 0.0082297) = 0.92669
    assert model.los_probability(30.0, 9.61, 0.16, shifted=False) == pytest.approx(0.92669, abs=1e-4)
    # overhead the link is almost surely LoS
    assert model.los_probability(90.0, 9.61, 0.16) > 0.9999


def test_achievable_rate_mixes_los_and_nlos():
    # 0.5 * 1 MHz * log2(1 + 1023) + 0.5 * 1 MHz * log2(1 + 3) = 0.5e6 * 10 + 0.5e6 * 2 = 6 Mbit/s
    assert model.achievable_rate(0.5, 1023.0, 3.0, B) == pytest.approx(6e6)


def test_hover_time_eq2():
    # d_r = 500 m, V = 20 m/s: crossing takes 2 * 500 / 20 = 50 s
    assert model.hover_time(60.0, 500.0, V) == pytest.approx(10.0)  # 60 - 50
    assert model.hover_time(30.0, 500.0, V) == 0.0  # the transfer fits in the crossing
    np.testing.assert_allclose(model.hover_time(np.array([0.0, 50.0, 75.0]), 500.0, V), [0.0, 0.0, 25.0])


def test_airspeed_eq3_head_tail_cross():
    assert model.airspeed(20.0, 5.0, 0.0) == pytest.approx(25.0)  # head wind: 20 + 5
    assert model.airspeed(20.0, 5.0, math.pi) == pytest.approx(15.0)  # tail wind: 20 - 5
    assert model.airspeed(20.0, 5.0, math.pi / 2) == pytest.approx(math.sqrt(425.0))  # 20.616
    # flying east into a wind blowing toward the west (from the east) is a head wind: rho = 0
    rho, ws = model.wind_angle(np.array([1.0, 0.0]), np.array([-5.0, 0.0]))
    assert rho == pytest.approx(0.0) and ws == pytest.approx(5.0)
    rho, _ = model.wind_angle(np.array([1.0, 0.0]), np.array([5.0, 0.0]))
    assert rho == pytest.approx(math.pi)


def test_slf_energy_eq4():
    # power at 20 m/s: 9.26e-4 * 8000 + 2250 / 20 = 7.408 + 112.5 = 119.908 W
    assert model.propulsion_power(20.0, C1, C2) == pytest.approx(119.908)
    # time (2 * 500 + 10000) / 20 = 550 s ; 550 * 119.908 = 65949.4 J
    assert model.slf_energy(500.0, 10_000.0, V, 20.0, C1, C2) == pytest.approx(65949.4)
    # airspeed 25 m/s (head wind): 9.26e-4 * 15625 + 90 = 104.469 W over 550 s = 57457.8 J
    assert model.slf_energy(500.0, 10_000.0, V, 25.0, C1, C2) == pytest.approx(57457.81, abs=0.1)


def test_circular_energy_eq5():
    # c2 / (g^2 r^2) = 2250 / (9.81^2 * 300^2) = 2.5977e-4 ; (9.26e-4 + 2.5977e-4) * 8000 = 9.4862
    # + 2250 / 20 = 112.5 -> 121.986 W ; over 10 s: 1219.86 J
    assert model.circular_energy(10.0, V, 300.0, C1, C2) == pytest.approx(1219.86, abs=0.01)
    assert model.circular_energy(0.0, V, 300.0, C1, C2) == 0.0


def test_hit_rate_and_utility_eq6_eq7():
    assert model.hit_rate(3, 52) == pytest.approx(3 / 52)
    assert model.hit_rate(3, 0) == 0.0
    # G = (1 * 0.2 + 0.5 * 0.4) / K with K = 5 -> 0.08
    assert model.utility([1.0, 0.5], [0.2, 0.4], 5) == pytest.approx(0.08)
    # normalised: (1 * 2 + 0.5 * 4) / (1 * 10 + 0.5 * 8) = 4 / 14
    assert model.normalised_utility([1.0, 0.5], [2, 4], [10, 8]) == pytest.approx(4 / 14)
    assert model.normalised_utility([1.0, 0.5], [10, 8], [10, 8]) == pytest.approx(1.0)


def test_energy_constraint():
    cap = E_WH * 3600.0  # 360000 J
    assert model.energy_feasible(300_000.0, 60_000.0, cap)
    assert not model.energy_feasible(300_001.0, 60_000.0, cap)
