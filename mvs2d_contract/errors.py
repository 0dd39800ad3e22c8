"""Errors of the contract: bad input that names the field and, where known, the view."""


class InputError(ValueError):
    """Invalid input: names the field (``"poses"``, ``"intrinsics"``, ``"references"``) and,
    where known, the view (0 = source).

    ``str(err)`` reads like ``poses[2]: rotation is not orthonormal (max |R^T R - I| = 0.31)``.
    """

    def __init__(self, field: str, problem: str, view: int | None = None) -> None:
        self.field = field
        self.view = view
        self.problem = problem
        where = field if view is None else f"{field}[{view}]"
        super().__init__(f"{where}: {problem}")


class GeometryError(InputError):
    """Invalid cameras: intrinsics, poses or their conventions."""


class ContractError(ValueError):
    """A model file that does not follow the ONNX contract; the message names what is wrong."""
