#!/usr/bin/env bash
# Mutation testing (mutmut 3) of the paper's laws (agent/control.py), their bounds
# (agent/bounds.py), the protocol decoder (zflock/protocol.py: decode, the _check_*s, Intake),
# the goal metrics (world/goals.py) and the key space (zflock/keys.py). Scores: MUTATION.md.
#
#   pip install 'mutmut>=3.10,<4'
#   tests/mutation.sh                 # all five modules (~50 min on 2 cores, 2 workers)
#   tests/mutation.sh 'zflock.keys*'  # only mutants whose name matches (mutmut's own filter)
#
# Why a staging copy: mutmut names a mutant after its file's path (agent/control.py ->
# agent.control.x_saturate__mutmut_1) and switches it on only in a module of that name, but the
# package-dir layout installs agent/ as zflock.agent. So the script lays the sources out as they
# are installed (zflock/, zflock/agent, zflock/world, zflock/tools) in $ZFLOCK_MUTATION_DIR and
# runs mutmut there; the repository is never touched. Tests are the in-process ones that exercise
# these modules (subprocess tests would import the unmutated editable install); hypothesis runs
# without shrinking (tests/conftest.py, ZFLOCK_MUTATION=1).
set -euo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
WORK=${ZFLOCK_MUTATION_DIR:-/tmp/zflock-mutation}
WORKERS=${ZFLOCK_MUTATION_WORKERS:-2}

rm -rf "$WORK"
mkdir -p "$WORK/tests"
cp -r "$ROOT/zflock" "$WORK/zflock"
cp -r "$ROOT/agent" "$WORK/zflock/agent"
cp -r "$ROOT/world" "$WORK/zflock/world"
cp -r "$ROOT/tools" "$WORK/zflock/tools"
cp "$ROOT/pyproject.toml" "$WORK/"
(cd "$ROOT/tests" && cp -r conftest.py helpers test_control.py test_protocol.py test_sim.py test_physics.py "$WORK/tests/")
find "$WORK" -name __pycache__ -prune -exec rm -rf {} +

cat > "$WORK/setup.cfg" <<'EOF'
[mutmut]
source_paths = zflock
only_mutate =
    zflock/agent/control.py
    zflock/agent/bounds.py
    zflock/protocol.py
    zflock/world/goals.py
    zflock/keys.py
pytest_add_cli_args_test_selection =
    tests/test_control.py
    tests/test_protocol.py
    tests/test_sim.py::test_first_tick_has_no_edges_and_rule_one_starts_the_graph
    tests/test_sim.py::test_equals_a_per_robot_brain_loop
    tests/test_sim.py::test_random_start_violating_the_precondition_is_flagged
    tests/test_sim.py::test_goal_hints_equal_an_unhinted_tracker_fed_from_the_recording[eq-check]
    tests/test_sim.py::test_final_state_is_the_state_at_the_end
    tests/test_sim.py::test_tracker_convergence_times_are_after_the_last_violation
    tests/test_sim.py::test_tracker_distances_collisions_commands_clips_and_size
    tests/test_sim.py::test_tracker_connectivity_from_tick_one
    tests/test_sim.py::test_tracker_bounds_and_obstacle_clearance
    tests/test_sim.py::test_tracker_precondition_values_and_warnings
    tests/test_sim.py::test_goals_table_marks_fails
    tests/test_physics.py
pytest_add_cli_args = -p no:cacheprovider -q -x -W ignore
max_children = WORKERS
EOF
sed -i "s/WORKERS/$WORKERS/" "$WORK/setup.cfg"

cd "$WORK"
export ZFLOCK_MUTATION=1
mutmut run --max-children "$WORKERS" "$@" || true
mutmut results --all true > "$WORK/results.txt" 2>&1 || mutmut results > "$WORK/results.txt" 2>&1 || true
python "$ROOT/tests/helpers/mutation_score.py" "$WORK" --save
