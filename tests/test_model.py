"""Positive-system validation and reports (etpo.shared.model) and plant files (etpo.shared.plant_file)."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from etpo.shared.errors import InputError, ModelError
from etpo.shared.model import PositiveSystem, as_matrix, metzler_violations, spectral_abscissa
from etpo.shared.plant_file import InputSchedule, load_plant_file, parse_plant, parse_vector

ROOT = Path(__file__).resolve().parents[1]
A1 = [[-1.0, 3.0], [0.0, -1.0]]
C1 = [[1.0, 0.0]]


# -- construction ---------------------------------------------------------------------------------


def test_example1_is_a_valid_positive_system_with_defaults() -> None:
    s = PositiveSystem(A1, C1)
    assert (s.n, s.r, s.m) == (2, 1, 0)
    assert s.state_names == ("x1", "x2") and s.output_names == ("y1",)
    assert s.state_units == ("", "")
    assert s.B.shape == (2, 0)
    rep = s.report()
    assert rep.hurwitz and rep.spectral_abscissa == pytest.approx(-1.0)
    assert rep.observable and rep.detectable and rep.warnings == []


def test_one_dimensional_c_is_one_output_row_and_one_dimensional_b_is_one_input_column() -> None:
    s = PositiveSystem(A1, [1.0, 0.0], [1.0, 2.0])
    assert s.C.shape == (1, 2)
    assert s.B.shape == (2, 1) and s.B[:, 0].tolist() == [1.0, 2.0]


def test_to_dict_from_dict_round_trip_keeps_matrices_names_and_units() -> None:
    s = PositiveSystem(A1, C1, [[1.0], [0.0]], state_names=["a", "b"], state_units=["m", "m"], name="p")
    t = PositiveSystem.from_dict(s.to_dict())
    assert np.array_equal(t.dense_A(), s.dense_A()) and np.array_equal(t.C, s.C) and np.array_equal(t.B, s.B)
    assert t.state_names == ("a", "b") and t.state_units == ("m", "m") and t.name == "p"


def test_autonomous_plant_round_trips_with_empty_b() -> None:
    s = PositiveSystem(A1, C1)
    assert PositiveSystem.from_dict(s.to_dict()).m == 0


def test_sparse_a_is_kept_sparse_and_reported() -> None:
    n = 500
    # A symmetric tridiagonal compartment chain: eigenvalues -1 + cos(k pi / (n + 1)), k = 1..n.
    A = sp.diags_array([np.full(n - 1, 0.5), np.full(n, -1.0), np.full(n - 1, 0.5)], offsets=[-1, 0, 1], format="csr")
    C = np.zeros((1, n))
    C[0, 0] = 1.0
    s = PositiveSystem(A, C, warn=False)
    assert s.is_sparse and s.n == n
    assert s.report().hurwitz and s.report().observable is None  # rank tests skipped above the dense limit
    assert s.report().spectral_abscissa == pytest.approx(-1.0 + np.cos(np.pi / (n + 1)), rel=1e-6)


@pytest.mark.parametrize(
    ("A", "C", "B", "needle"),
    [
        ([[-1.0, -0.5], [0.0, -1.0]], C1, None, "A is not Metzler: A[0,1] = -0.5"),
        (A1, [[1.0, -0.2]], None, "C must be non-negative: C[0,1] = -0.2"),
        (A1, C1, [[1.0], [-3.0]], "B must be non-negative: B[1,0] = -3"),
        ([[-1.0, float("nan")], [0.0, -1.0]], C1, None, "A[0,1] = nan is not a finite number"),
        (A1, [[float("inf"), 0.0]], None, "C[0,0] = inf is not a finite number"),
        ([[-1.0, 3.0, 0.0], [0.0, -1.0, 0.0]], C1, None, "A must be square, got shape 2x3"),
        (A1, [[1.0, 0.0, 0.0]], None, "C must have 2 columns, got shape 1x3"),
        (A1, C1, [[1.0]], "B must have 2 rows"),
        ([], C1, None, "A must have at least one state"),
        ([["a", "b"], ["c", "d"]], C1, None, "A must be a matrix of numbers"),
        ([[[-1.0]]], C1, None, "A must be 2-D"),
    ],
)
def test_invalid_models_fail_with_a_message_naming_the_problem(A, C, B, needle: str) -> None:
    with pytest.raises(ModelError, match=None) as info:
        PositiveSystem(A, C, B)
    assert needle in str(info.value)


def test_model_error_is_an_input_error() -> None:
    # The CLI turns every InputError into one line and exit code 2.
    assert issubclass(ModelError, InputError)


def test_sparse_a_with_a_negative_off_diagonal_is_rejected() -> None:
    A = sp.csr_array(np.array([[-1.0, 0.0], [-0.1, -1.0]]))
    with pytest.raises(ModelError, match=r"A\[1,0\] = -0.1"):
        PositiveSystem(A, C1)


def test_sparse_a_with_nan_is_rejected() -> None:
    A = sp.csr_array(np.array([[-1.0, np.nan], [0.0, -1.0]]))
    with pytest.raises(ModelError, match="not a finite number"):
        PositiveSystem(A, C1)


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"state_names": ["a"]}, "state_names must list 2 names, got 1"),
        ({"state_names": ["a", "a"]}, "state_names must be distinct"),
        ({"output_names": ["y", "z"]}, "output_names must list 1 names"),
        ({"state_units": ["m"]}, "state_units must list 2 units"),
    ],
)
def test_bad_names_and_units_are_rejected(kwargs: dict, needle: str) -> None:
    with pytest.raises(ModelError) as info:
        PositiveSystem(A1, C1, **kwargs)
    assert needle in str(info.value)


def test_from_dict_needs_a_and_c() -> None:
    with pytest.raises(ModelError, match="needs both 'A' and 'C'"):
        PositiveSystem.from_dict({"A": A1})


# -- reports ----------------------------------------------------------------------------------------


def test_unobservable_but_detectable_pair_is_a_warning_not_an_error() -> None:
    # x2 is upstream of nothing measured: C sees x1 only and x1 does not depend on x2.
    A = [[-1.0, 0.0], [1.0, -2.0]]
    with pytest.warns(UserWarning, match="not observable but is detectable"):
        s = PositiveSystem(A, C1)
    rep = s.report()
    assert rep.observable is False and rep.detectable is True and rep.hurwitz


def test_unstable_undetectable_plant_is_reported() -> None:
    A = [[-1.0, 0.0], [0.0, 0.5]]  # x2 unstable and invisible
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        s = PositiveSystem(A, C1)
    rep = s.report()
    assert not rep.hurwitz and rep.spectral_abscissa == pytest.approx(0.5)
    assert rep.detectable is False
    text = " ".join(str(w.message) for w in caught)
    assert "not detectable" in text and "not Hurwitz" in text


def test_warn_false_is_silent() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        PositiveSystem([[-1.0, 0.0], [1.0, -2.0]], C1, warn=False)


def test_metzler_violations_lists_worst_first_for_dense_and_sparse() -> None:
    M = np.array([[-1.0, -0.1, -2.0], [0.0, -1.0, 0.0], [-0.5, 0.0, -1.0]])
    dense = metzler_violations(M)
    assert dense == [(0, 2, -2.0), (2, 0, -0.5), (0, 1, -0.1)]
    assert metzler_violations(sp.csr_array(M)) == dense
    assert metzler_violations(M, tol=0.2) == [(0, 2, -2.0), (2, 0, -0.5)]


def test_spectral_abscissa_sparse_matches_dense() -> None:
    rng = np.random.default_rng(3)
    n = 450
    off = sp.random_array((n, n), density=0.01, rng=rng, format="csr")
    off.setdiag(0)
    A = off - sp.diags_array(np.asarray(off.sum(axis=1)).ravel() + 1.0)
    assert spectral_abscissa(sp.csr_array(A)) == pytest.approx(spectral_abscissa(A.toarray()), abs=1e-7)


def test_as_matrix_reads_a_vector_as_one_row() -> None:
    assert as_matrix([1, 2, 3], "v").shape == (1, 3)


# -- plant files --------------------------------------------------------------------------------------


def test_academic_example_file_matches_the_paper() -> None:
    pf = load_plant_file(ROOT / "examples" / "academic.toml")
    assert pf.system.dense_A().tolist() == A1 and pf.system.C.tolist() == C1
    assert pf.scenario.x0.tolist() == [1.2, 1.8]
    assert np.all(pf.scenario.xhat0 >= pf.scenario.x0)  # the upper estimate starts above the state
    assert pf.scenario.horizon == 10.0


def _write(tmp_path: Path, text: str, name: str = "p.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[plant\nA = 1", "is not valid TOML"),
        ("[scenario]\nx0 = [1.0]", "no [plant] table"),
        ('[plant]\nmodel = "spline"\nA = [[-1.0]]\nC = [[1.0]]', "unknown plant.model 'spline'"),
        ('[plant]\nmodel = "three_tank"', "needs a [three_tank] table"),
        ("[plant]\nA = [[-1.0, -1.0], [0.0, -1.0]]\nC = [[1.0, 0.0]]", "A is not Metzler: A[0,1] = -1"),
        ("[plant]\nA = [[-1.0, 3.0], [0.0, -1.0]]\nC = [[-1.0, 0.0]]", "C must be non-negative"),
        ("[plant]\nA = [[-1.0, nan], [0.0, -1.0]]\nC = [[1.0, 0.0]]", "A[0,1] = nan is not a finite number"),
        ("[plant]\nA = [[-1.0, 3.0], [0.0, -1.0]]", "needs both 'A' and 'C'"),
        ("[plant]\nA = [[-1.0]]\nC = [[1.0]]\n[scenario]\nx0 = [1.0, 2.0]", "scenario.x0 must have 1 entries, got 2"),
        ("[plant]\nA = [[-1.0]]\nC = [[1.0]]\n[scenario]\nx0 = [-1.0]", "scenario.x0[0] must be non-negative"),
        (
            "[plant]\nA = [[-1.0]]\nC = [[1.0]]\n[scenario]\nhorizon = -3",
            "scenario.horizon must be a positive number, got -3",
        ),
        ("[plant]\nA = [[-1.0]]\nC = [[1.0]]\n[scenario]\ninput = [1.0]", "the plant has no inputs"),
        (
            "[plant]\nA = [[-1.0]]\nC = [[1.0]]\nB = [[1.0]]\n[scenario]\n"
            "input = {times = [0.0, 0.0], values = [1, 2]}",
            "strictly increasing",
        ),
        (
            "[plant]\nA = [[-1.0]]\nC = [[1.0]]\nB = [[1.0]]\n[scenario]\ninput = {times = [0.0], values = [-1.0]}",
            "scenario.input.values[0][0] must be non-negative, got -1.0",
        ),
    ],
)
def test_malformed_plant_files_fail_with_one_clear_message(tmp_path: Path, text: str, needle: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(InputError) as info:
        load_plant_file(path)
    msg = str(info.value)
    assert needle in msg and "\n" not in msg


def test_model_errors_name_the_file(tmp_path: Path) -> None:
    path = _write(tmp_path, "[plant]\nA = [[-1.0, -1.0], [0.0, -1.0]]\nC = [[1.0, 0.0]]", "bad_plant.toml")
    with pytest.raises(ModelError, match=r"bad_plant\.toml: plant\.A is not Metzler"):
        load_plant_file(path)


def test_missing_directory_and_binary_files_are_input_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="does not exist"):
        load_plant_file(tmp_path / "nope.toml")
    with pytest.raises(InputError, match="is a directory"):
        load_plant_file(tmp_path)
    binary = tmp_path / "b.toml"
    binary.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(InputError, match="not UTF-8"):
        load_plant_file(binary)


def test_input_schedule_is_piecewise_constant() -> None:
    sched = InputSchedule.parse({"times": [0.0, 1.0, 2.5], "values": [[1.0], [2.0], [0.5]]}, 1)
    assert sched.at(-1.0).tolist() == [1.0]  # the first value holds before times[0]
    assert sched.at(0.999).tolist() == [1.0] and sched.at(1.0).tolist() == [2.0] and sched.at(9.0).tolist() == [0.5]
    assert sched.switch_times(0.5, 3.0) == [1.0, 2.5]


def test_parse_vector_accepts_text_and_rejects_bad_lengths() -> None:
    assert parse_vector("1, 2;3", "v", 3).tolist() == [1.0, 2.0, 3.0]
    with pytest.raises(InputError, match="v must have 2 entries, got 3"):
        parse_vector([1, 2, 3], "v", 2)
    with pytest.raises(InputError, match="comma-separated numbers"):
        parse_vector("1,x", "v", 2)


def test_parse_plant_defaults_the_name_and_scenario() -> None:
    pf = parse_plant({"plant": {"A": [[-2.0]], "C": [[1.0]]}})
    assert pf.system.name == "plant" and pf.scenario.horizon == 10.0
    assert np.all(pf.scenario.xhat0 >= pf.scenario.x0)
