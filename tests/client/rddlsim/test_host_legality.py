"""``ippc host`` and state-dependent preconditions (issue 13): an action that a precondition forbids in the current
state is illegal there (``HostedInstance.legal_in`` names the constraint), one it allows is played."""

from __future__ import annotations

import numpy as np
import pytest

from client.rddlsim.hosted import ResolvedAction, host_instance
from client.results.instances import InstanceRef
from planner.rddl import repository

needs_repository = pytest.mark.skipif(not repository.available(), reason="the optional rddlrepository package is not "
                                      "installed (pip install -e '.[domains]'; make test installs it)")


@needs_repository
def test_a_course_already_passed_cannot_be_taken() -> None:
    hosted = host_instance(InstanceRef("ippc2018/academic_advising:1"))
    mdp = hosted.mdp
    take = next(k for k in range(mdp.n_actions) if mdp.action_name(k).startswith("take-course("))
    course = mdp.action_name(take)[len("take-course"):]
    passed = mdp.state_names.index(f"passed{course}")
    state = np.array(mdp.init_state)
    state[passed] = 0
    action = ResolvedAction(take, (mdp.action_name(take),))
    assert hosted.legal_in(state, action) == action
    state[passed] = 1
    refused = hosted.legal_in(state, action)
    assert refused.index is None and refused.true_fluents == action.true_fluents
    assert refused.illegal is not None and f"illegal action take-course{course}" in refused.illegal
    assert "take-course(?c) => ~passed(?c)" in refused.illegal
