"""The bus contract: the DBC files and the code that encodes, checks and decodes them.

Authenticated commands (AES-CMAC, freshness) are in dbc.secoc, imported where a key is used.
The names below load on first use (cantools takes a while to import; `--help` must not wait)."""

CORNERS = ("FL", "FR", "RL", "RR")
_FROM_CODEC = ("DEFAULT_DBC", "SECURED_DBC", "REJECT_REASONS", "Contract", "ContractError", "FrameRejected", "Packer",
               "Parser", "crc8_sae_j1850")
__all__ = ["CORNERS", *_FROM_CODEC]


def __getattr__(name):
    if name in _FROM_CODEC:
        from . import codec

        return getattr(codec, name)
    raise AttributeError(f"module 'dbc' has no attribute {name!r}")
