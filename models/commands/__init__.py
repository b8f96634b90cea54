"""``onboard train`` and ``onboard evaluate`` (imported only when run)."""
