"""The safe evaluator of non-linear mimic expressions."""

from __future__ import annotations

import math

import pytest

from zee.model.expr import ExpressionError, compile_expression, evaluate


def test_heri_expressions_evaluate_like_the_formula() -> None:
    text = ("0.08519*2.71828^(-((x-0.9172)/0.1817)^2) + 21500000000000*2.71828^(-((x-32.2)/5.513)^2) + "
            "-714900*2.71828^(-((x--17.93)/4.61)^2) + 0.2555*2.71828^(-((x-0.7317)/1.105)^2)")
    fn = compile_expression(text)
    for x in (0.0, 0.7, 1.9):
        expected = (0.08519 * 2.71828 ** (-(((x - 0.9172) / 0.1817) ** 2))
                    + 21500000000000 * 2.71828 ** (-(((x - 32.2) / 5.513) ** 2))
                    - 714900 * 2.71828 ** (-(((x + 17.93) / 4.61) ** 2))
                    + 0.2555 * 2.71828 ** (-(((x - 0.7317) / 1.105) ** 2)))
        assert evaluate(fn, x) == pytest.approx(expected, rel=1e-12)
    assert evaluate(compile_expression("-0.1028*x^4 + 0.4311*x^3"), 2.0) == pytest.approx(-0.1028 * 16 + 0.4311 * 8)
    assert evaluate(compile_expression("exp(x) + sin(pi*x)"), 1.0) == pytest.approx(math.e, abs=1e-12)


@pytest.mark.parametrize("text", [
    "__import__('os').system('true')", "x.real", "y + 1", "[x]", "x if x else 1", "lambda: 1", "open('f')",
    "x ** 'a'", "(x + 1", "", "1 < x", "True",
])
def test_anything_else_is_refused(text: str) -> None:
    with pytest.raises(ExpressionError):
        compile_expression(text)


def test_evaluation_errors_are_typed() -> None:
    with pytest.raises(ExpressionError, match="x=0"):
        evaluate(compile_expression("1/x"), 0.0)
    with pytest.raises(ExpressionError):
        evaluate(compile_expression("(-x)^0.5"), 2.0)  # complex result
    with pytest.raises(ExpressionError):
        evaluate(compile_expression("10^(10^x)"), 5.0)  # overflow
