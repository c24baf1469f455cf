"""The ATDN vision core: geometry, data, flow, VO, mapper, losses, training, relocalization.

Nothing here knows about HTTP, and nothing heavy happens at import.
"""
