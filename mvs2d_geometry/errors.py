"""The one error type of the geometry contract."""


class GeometryError(ValueError):
    """Invalid cameras: names the field (``"poses"``, ``"intrinsics"``) and, where known, the view.

    ``str(err)`` reads like ``poses[2]: rotation is not orthonormal (max |R^T R - I| = 0.31)``.
    """

    def __init__(self, field: str, problem: str, view: int | None = None) -> None:
        self.field = field
        self.view = view
        self.problem = problem
        where = field if view is None else f"{field}[{view}]"
        super().__init__(f"{where}: {problem}")
