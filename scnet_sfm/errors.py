"""What a user must fix. The CLI prints these as one line and exits non-zero; anything else is a
bug and keeps its traceback."""


class ScnetError(Exception):
    """Base of every error whose message tells the user what to change."""


class ConfigError(ScnetError):
    """A configuration the user can fix: unknown key, wrong type, invalid value."""


class DatabaseError(ScnetError):
    """A COLMAP database (or its journal) cannot be used; the message says why and what to do."""


class WeightsError(ScnetError):
    """A weights file that cannot be used: missing, another architecture, not safetensors."""


class MappingError(ScnetError):
    """Extraction, matching or mapping cannot run on the given images or workspace."""


class VizError(ScnetError):
    """A rerun recording cannot be made as asked."""


class GeometryError(ScnetError):
    """Keypoints or matches that cannot describe a pair (wrong shape, out-of-range indices)."""


class EvaluationError(ScnetError):
    """Ground truth or databases that cannot be evaluated together."""


class DataError(ScnetError):
    """A training pairs file that cannot be read or written."""
