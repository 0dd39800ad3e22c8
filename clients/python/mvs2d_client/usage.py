"""What both commands of ``mvs2d-client`` share: the usage error and the units line."""

from mvs2d_client.scale import UnitScale


class UsageError(ValueError):
    """Options that do not fit the input: exit 2 with the message."""


def units_line(unit_scale: UnitScale) -> str:
    """The summary line that says what unit each written file is in."""
    return (
        f"units: .npy and .ply in the poses' unit, {unit_scale}; "
        "*.png depth in millimetres of metric depth"
    )
