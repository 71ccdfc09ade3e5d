"""The bus contract: the DBC file and the code that encodes, checks and decodes it."""

from .codec import (  # noqa: F401
    CORNERS,
    DEFAULT_DBC,
    REJECT_REASONS,
    Contract,
    ContractError,
    FrameRejected,
    Packer,
    Parser,
    crc8_sae_j1850,
)
