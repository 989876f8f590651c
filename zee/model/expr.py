"""Safe evaluator for the non-linear mimic couplings of some URDFs (`nlFunPos="0.3*x^2 + …"`).

The expression is parsed with Python's own parser (after `^` → `**`) and only a whitelist of nodes is
accepted: numbers, the variable `x`, + - * / ** and a few math functions. It is compiled into nested
closures once, so evaluation never touches `eval` and costs about a microsecond.
"""

from __future__ import annotations

import ast
import math
import operator
from collections.abc import Callable

from schemas.messages import ErrorCode
from zee.errors import LimitExceeded, ZeeError
from zee.model.limits import EXPRESSION_CHARS, EXPRESSION_DEPTH

Fn = Callable[[float], float]

_BINARY: dict[type[ast.operator], Callable[[float, float], float]] = {
    ast.Add: operator.add,
    ast.Sub: operator.sub,
    ast.Mult: operator.mul,
    ast.Div: operator.truediv,
    ast.Pow: operator.pow,
}
_UNARY: dict[type[ast.unaryop], Callable[[float], float]] = {ast.USub: operator.neg, ast.UAdd: operator.pos}
_FUNCTIONS: dict[str, Callable[[float], float]] = {
    "exp": math.exp,
    "sin": math.sin,
    "cos": math.cos,
    "tan": math.tan,
    "sqrt": math.sqrt,
    "abs": abs,
    "log": math.log,
}
_CONSTANTS = {"pi": math.pi, "e": math.e}


class ExpressionError(ZeeError, ValueError):
    """The text is not an expression of `x` that zee accepts (a ValueError too, as it always was)."""

    code = "bad_expression"
    reply_code = ErrorCode.BAD_REQUEST


def compile_expression(text: str) -> Fn:
    """Compile `text` (a function of `x`) into a callable; raise ExpressionError if it is not allowed."""
    try:
        EXPRESSION_CHARS.check(len(text))
        tree = ast.parse(text.replace("^", "**"), mode="eval")
        # _build recurses once per level: a long flat sum is as deep as it has terms.
        EXPRESSION_DEPTH.check(_depth(tree.body))
    except LimitExceeded as exc:
        raise ExpressionError(exc.problem) from None
    except SyntaxError as exc:
        raise ExpressionError(f"not an expression: {exc.msg} at column {exc.offset}") from None
    except (RecursionError, MemoryError):  # the parser's own nesting limits, before ours is reached
        raise ExpressionError("not an expression: nested too deeply") from None
    return _build(tree.body)


def _depth(root: ast.AST) -> int:
    """Nesting depth of a syntax tree, without recursion."""
    deepest, stack = 0, [(root, 1)]
    while stack:
        node, depth = stack.pop()
        deepest = max(deepest, depth)
        stack.extend((child, depth + 1) for child in ast.iter_child_nodes(node))
    return deepest


def _build(node: ast.expr) -> Fn:
    match node:
        case ast.Constant(value=float() | int() as value) if not isinstance(value, bool):
            constant = float(value)
            return lambda x: constant
        case ast.Name(id="x"):
            return lambda x: x
        case ast.Name(id=name) if name in _CONSTANTS:
            constant = _CONSTANTS[name]
            return lambda x: constant
        case ast.BinOp(left=left, op=op, right=right) if type(op) in _BINARY:
            fn, a, b = _BINARY[type(op)], _build(left), _build(right)
            return lambda x: fn(a(x), b(x))
        case ast.UnaryOp(op=op, operand=operand) if type(op) in _UNARY:
            unary, a = _UNARY[type(op)], _build(operand)
            return lambda x: unary(a(x))
        case ast.Call(func=ast.Name(id=name), args=[arg], keywords=[]) if name in _FUNCTIONS:
            function, a = _FUNCTIONS[name], _build(arg)
            return lambda x: function(a(x))
    raise ExpressionError(f"'{ast.unparse(node)}' is not allowed (only numbers, x, + - * / ^ and math functions)")


def evaluate(fn: Fn, x: float) -> float:
    """Evaluate a compiled expression, turning math errors and non-finite results into ExpressionError."""
    try:
        value = float(fn(x))
    except (ArithmeticError, ValueError, TypeError) as exc:
        raise ExpressionError(f"cannot be evaluated at x={x!r}: {exc}") from None
    if not math.isfinite(value):
        raise ExpressionError(f"is not finite at x={x!r}")
    return value
