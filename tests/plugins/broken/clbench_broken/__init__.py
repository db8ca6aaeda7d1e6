class NotAMethod:
    """Has none of the Method interface."""
