"""``experiments.fingerprint``: the check that a refactor changed no result (its runs are not trained here)."""

import numpy as np

from experiments import fingerprint


def test_fingerprint_compare_names_each_run_and_field_that_differ():
    run = {"eval_return": [[(1.5).hex(), (2.0).hex()]], "elbo": [[(0.25).hex(), (0.5).hex()]], "state": "ab"}
    reference = {"runs": {"pendulum/tsr": run, "pendulum/or": run}}
    assert fingerprint.compare({"runs": {"pendulum/tsr": dict(run)}}, reference) == []
    nudged = dict(run, elbo=[[(0.25).hex(), float(np.nextafter(0.5, 1.0)).hex()]])  # one ulp
    record = {"runs": {"pendulum/tsr": nudged, "pendulum/ror": run}}
    assert fingerprint.compare(record, reference) == ["pendulum/tsr: differs in elbo", "pendulum/ror: not in the reference"]
