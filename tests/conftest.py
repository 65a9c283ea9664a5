import os
import sys

from hypothesis import HealthCheck, settings

sys.path.insert(0, os.path.dirname(__file__))

# Property tests are reproducible by default: "ci" derives every example from the test's
# own name (derandomize) and keeps no example database, so each machine, each run and
# each xdist worker draws the same examples, whatever .hypothesis/ holds, and a failure
# seen once is seen again. CI machines are small and shared: no per-example deadlines,
# a bounded number of examples.
# HYPOTHESIS_PROFILE=explore searches at random (more examples, the local database
# replaying past failures) when hunting for new bugs; a failure it finds should become a
# fixed-seed test or an @example.
settings.register_profile(
    "ci",
    deadline=None,
    max_examples=25,
    derandomize=True,
    database=None,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.register_profile(
    "explore",
    settings.get_profile("ci"),
    max_examples=200,
    derandomize=False,
    database=settings.get_profile("default").database,
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
