"""SvgdOptions: validation, immutability, and reading pydrake SolverOptions."""
import dataclasses

import numpy as np
import pytest

from pydrake.solvers import SnoptSolver, SolverOptions

from drake_svgd.options import METHODS, SvgdOptions
from drake_svgd.solver import SvgdSolver

from reference_programs import inequality_program


def test_defaults():
    o = SvgdOptions()
    assert o.method == "hybrid" and o.method in METHODS
    assert o.formulation == "augmented_lagrangian"
    assert o.tolerance == 1e-6
    # hybrid treats the box as inequality rows (its restoration then handles bounds like any
    # row); p maps the box with tanh; Q projects.
    assert o.resolved_box == "inequalities"
    assert SvgdOptions(method="p").resolved_box == "tanh"
    assert SvgdOptions(method="Q").resolved_box == "project"
    assert SvgdOptions(method="p", box="sin").resolved_box == "sin"


def test_methods_are_data():
    assert METHODS == ("hybrid", "Q", "p")
    for m in METHODS:
        assert SvgdOptions(method=m).method == m


@pytest.mark.parametrize("field, value, match", [
    ("num_particles", 0, r"`num_particles` must be a positive int, got 0"),
    ("num_particles", 2.0, r"`num_particles` must be a positive int, got 2.0"),
    ("alpha", -1.0, r"`alpha` must be a positive finite number, got -1.0"),
    ("alpha", np.inf, r"`alpha` must be a positive finite number, got inf"),
    ("alpha", np.nan, r"`alpha` must be a positive finite number, got nan"),
    ("tolerance", 0.0, r"`tolerance` must be a positive finite number, got 0.0"),
    ("initial_std", "1", r"`initial_std` must be a positive finite number, got '1'"),
    ("bandwidth_factor", 0, r"`bandwidth_factor` must be a positive finite number"),
    ("max_steps", 0, r"`max_steps` must be a positive int, got 0"),
    ("max_outer_iterations", 1.5, r"`max_outer_iterations` must be a positive int"),
    ("inner_max_steps", -3, r"`inner_max_steps` must be a positive int, got -3"),
    ("pooling", "median", r"`pooling` must be 'min', 'max' or 'mean', got 'median'"),
    ("seed", 1.0, r"`seed` must be an int or None, got 1.0"),
    ("method", "Q_method", r"`method` must be one of \('hybrid', 'Q', 'p'\)"),
    ("kernel", "RBF", r"`kernel` must be one of \('rbf', 'independent'\) or a kernel object"),
    ("box", "Tanh", r"`box` must be one of \('project', 'tanh', 'sigmoid', 'sin', "
                    r"'inequalities'\) or None, got 'Tanh'"),
])
def test_bad_values_raise_naming_the_option(field, value, match):
    with pytest.raises(ValueError, match=match):
        SvgdOptions(**{field: value})


def test_restore_infeasible_defaults_off_and_the_hybrid_always_restores():
    assert SvgdOptions().restore_infeasible is False
    assert not SvgdOptions(method="Q").restores and not SvgdOptions(method="p").restores
    assert SvgdOptions(method="Q", restore_infeasible=True).restores
    # The restoration is the hybrid's last phase: the flag does not turn it off.
    assert SvgdOptions(method="hybrid").restores
    assert SvgdOptions(method="hybrid", restore_infeasible=False).restores


def test_restore_infeasible_rejects_a_non_bool():
    with pytest.raises(ValueError, match=r"`restore_infeasible` must be True or False, "
                                         r"got 'no'"):
        SvgdOptions(method="p", restore_infeasible="no")


def test_restore_infeasible_through_solver_options():
    opts = SolverOptions()
    opts.SetOption(SvgdSolver.id(), "method", "Q")
    opts.SetOption(SvgdSolver.id(), "restore_infeasible", 1)   # int for a bool field
    o = SvgdOptions.from_solver_options(opts)
    assert o.restore_infeasible is True and o.restores


def test_q_with_projection_is_fine():
    assert SvgdOptions(method="Q", box="project").resolved_box == "project"


def test_frozen_and_replace():
    o = SvgdOptions(num_particles=10)
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.num_particles = 11
    o2 = o.replace(num_particles=11)
    assert (o.num_particles, o2.num_particles) == (10, 11)
    with pytest.raises(ValueError, match=r"`num_particles` must be a positive int"):
        o.replace(num_particles=0)   # replace validates too


def test_parameter_mappings_are_frozen_copies():
    params = {"initial_penalty": 10.0}
    o = SvgdOptions(formulation_parameters=params)
    params["initial_penalty"] = 99.0           # the caller's dict is not aliased
    assert o.formulation_parameters["initial_penalty"] == 10.0
    with pytest.raises(TypeError):
        o.formulation_parameters["initial_penalty"] = 1.0
    with pytest.raises(TypeError):
        o.step_parameters["initial_step"] = 1.0


def test_no_mutable_default_shared_between_instances():
    a, b = SvgdOptions(), SvgdOptions()
    assert dict(a.formulation_parameters) == dict(b.formulation_parameters) == {}


# --- SolverOptions ----------------------------------------------------------------------

def test_from_solver_options_reads_only_svgd_entries():
    opts = SolverOptions()
    opts.SetOption(SvgdSolver.id(), "num_particles", 20)
    opts.SetOption(SvgdSolver.id(), "alpha", 3)            # int for a float field
    opts.SetOption(SvgdSolver.id(), "method", "Q")
    opts.SetOption(SvgdSolver.id(), "feasibility_phase", 1)  # int for a bool field
    opts.SetOption(SnoptSolver.id(), "Major iterations limit", 7)   # another solver's
    o = SvgdOptions.from_solver_options(opts)
    assert o == SvgdOptions(num_particles=20, alpha=3.0, method="Q", feasibility_phase=True)
    assert isinstance(o.alpha, float) and o.feasibility_phase is True


def test_from_solver_options_empty_gives_defaults():
    assert SvgdOptions.from_solver_options(SolverOptions()) == SvgdOptions()


def test_from_solver_options_unknown_name_raises():
    opts = SolverOptions()
    opts.SetOption(SvgdSolver.id(), "num_particle", 20)
    opts.SetOption(SvgdSolver.id(), "Alpha", 2.0)
    with pytest.raises(ValueError, match=r"unknown SVGD option\(s\) \['Alpha', 'num_particle'\] "
                                         r"in SolverOptions; known: \[.*'num_particles'"):
        SvgdOptions.from_solver_options(opts)


def test_from_solver_options_validates_values():
    opts = SolverOptions()
    opts.SetOption(SvgdSolver.id(), "method", "X")
    with pytest.raises(ValueError, match=r"`method` must be one of"):
        SvgdOptions.from_solver_options(opts)


def test_solver_options_path_gives_the_same_result_as_svgd_options():
    ref = inequality_program()
    values = dict(num_particles=20, alpha=5.0, seed=3, method="Q", max_steps=80,
                  initial_std=0.5, formulation="quadratic_penalty")
    opts = SolverOptions()
    for key, value in values.items():
        opts.SetOption(SvgdSolver.id(), key, value)
    a = SvgdSolver().Solve(ref.prog, None, opts)
    b = SvgdSolver().Solve(ref.prog, None, SvgdOptions(**values))
    assert a.options == b.options
    assert np.array_equal(a.GetParticles(), b.GetParticles())
    assert a.num_gradient_steps == b.num_gradient_steps

