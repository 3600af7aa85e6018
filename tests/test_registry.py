"""build_named: a part from its name and keyword parameters, or a ready object as it is."""
from dataclasses import dataclass

import pytest

from drake_svgd.stein.formulations import (
    FORMULATIONS,
    AugmentedLagrangian,
    QuadraticPenalty,
    make_formulation,
)
from drake_svgd.stein.registry import build_named
from drake_svgd.stein.step_size import STEP_RULES, make_step_rule


@dataclass(frozen=True)
class Halving:
    factor: float = 0.5


@dataclass(frozen=True)
class Doubling:
    factor: float = 2.0
    cap: float = 10.0


REGISTRY = {"halving": Halving, "doubling": Doubling}


def _build(name_or_object, **parameters):
    return build_named(REGISTRY, name_or_object, parameters, "rule")


def test_by_name_builds_the_registered_class_with_the_parameters():
    assert _build("halving") == Halving()
    assert _build("doubling", cap=3.0) == Doubling(factor=2.0, cap=3.0)
    assert type(_build("doubling")) is Doubling


def test_by_object_returns_the_same_object():
    part = Doubling(cap=1.0)
    assert _build(part) is part
    # Any non-string is taken as a ready object, registered class or not.
    other = object()
    assert _build(other) is other


def test_unknown_name_lists_the_known_ones():
    with pytest.raises(ValueError, match=r"unknown `rule` 'tripling'; expected one of "
                                         r"\('halving', 'doubling'\)"):
        _build("tripling")


def test_names_are_case_sensitive():
    with pytest.raises(ValueError, match="unknown `rule` 'Halving'"):
        _build("Halving")


def test_parameters_with_an_object_raise():
    with pytest.raises(ValueError, match=r"parameters given with a `rule` object; "
                                         r"configure the object instead"):
        _build(Halving(), factor=0.25)


def test_empty_parameters_with_an_object_are_fine():
    part = Halving()
    assert build_named(REGISTRY, part, {}, "rule") is part


def test_bad_parameter_names_the_option_and_the_part():
    with pytest.raises(ValueError, match=r"bad parameters for `rule` 'halving': .*"
                                         r"unexpected keyword argument 'cap'"):
        _build("halving", cap=3.0)


def test_value_errors_of_the_constructor_pass_through_unchanged():
    # Only a TypeError (wrong keywords) is reworded; a constructor's own check keeps its text.
    with pytest.raises(ValueError, match="initial_penalty") as info:
        make_formulation("quadratic_penalty", initial_penalty=-1.0)
    assert "bad parameters" not in str(info.value)


def test_the_formulation_registry_goes_through_build_named():
    built = make_formulation("augmented_lagrangian", initial_penalty=10.0)
    assert isinstance(built, AugmentedLagrangian) and built.initial_penalty == 10.0
    ready = QuadraticPenalty(initial_penalty=2.0)
    assert make_formulation(ready) is ready
    with pytest.raises(ValueError, match=r"unknown `formulation` 'al'; expected one of "
                       + r"\(" + ", ".join(repr(n) for n in FORMULATIONS) + r"\)"):
        make_formulation("al")
    with pytest.raises(ValueError, match="bad parameters for `formulation` 'log_barrier'"):
        make_formulation("log_barrier", growth=2.0)
    with pytest.raises(ValueError, match="parameters given with a `formulation` object"):
        make_formulation(ready, initial_penalty=3.0)


def test_the_step_rule_registry_goes_through_build_named():
    name = next(iter(STEP_RULES))
    assert isinstance(make_step_rule(name), STEP_RULES[name])
    with pytest.raises(ValueError, match="unknown `step_rule` 'sgd'; expected one of"):
        make_step_rule("sgd")
    with pytest.raises(ValueError, match=f"bad parameters for `step_rule` '{name}'"):
        make_step_rule(name, no_such_parameter=1.0)
