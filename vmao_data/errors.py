"""The one exception type the CLI turns into a one-line error and a non-zero exit code."""


class VmaoError(Exception):
    """Bad input or a refused operation. The message names the culprit (file, element, value)."""


class AssetError(VmaoError):
    """A PartNet-Mobility folder or a built asset that cannot be converted or used."""
