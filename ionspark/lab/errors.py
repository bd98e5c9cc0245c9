"""The one error the launcher raises for what a user asked that it cannot do."""


class LaunchError(ValueError):
    """A run cannot start or did not finish: one line saying what, for the caller to show."""
