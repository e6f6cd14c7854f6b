"""Suite-wide test settings."""

from hypothesis import HealthCheck, settings

# No timing asserts on these shared machines: hypothesis' per-example deadline is one.
settings.register_profile(
    "brakebench", deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile("brakebench")
