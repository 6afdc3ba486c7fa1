"""Broken plugins: importing this package works; its ``needs_missing_dep`` module does not."""


class NotAMethod:
    """Has no Config, no uses_folds and no adapt: not an fsbench method."""

    def predict(self, obs):
        return obs
