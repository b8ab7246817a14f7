"""The base of every configuration model, in a module of its own so that stage configs can
subclass it without importing the composed configuration (which imports them)."""

from pydantic import BaseModel, ConfigDict


class StrictModel(BaseModel):
    """Unknown keys are errors; values are validated on assignment too."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)
