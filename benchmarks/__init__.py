"""Scripts that measure and compare (`python benchmarks/<name>.py`); a package only so that their
tests import them as `benchmarks.<name>`. Nothing else imports them."""
