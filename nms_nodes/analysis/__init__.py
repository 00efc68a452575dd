"""Offline analyses of recorded studies: ``virtual_limb`` (Study B, SPEC B5)."""

__all__: list[str] = []
