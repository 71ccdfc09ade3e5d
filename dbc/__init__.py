"""The bus contract: the DBC files and the code that encodes, checks and decodes them.

Authenticated commands (AES-CMAC, freshness) are in dbc.secoc, imported where a key is used."""

from .codec import (  # noqa: F401
    CORNERS,
    DEFAULT_DBC,
    SECURED_DBC,
    REJECT_REASONS,
    Contract,
    ContractError,
    FrameRejected,
    Packer,
    Parser,
    crc8_sae_j1850,
)
