"""
The fuzz campaign against the running nodes (trunk_system.fuzz_nodes.run_campaign).

The simulator (real time, low rate), the shape estimator, the controller and the shape
publisher run as processes, as the README starts them. Every subscribed topic in turn
gets 2000 malformed messages from a seeded RNG (random and extreme field values, wrong
lengths, random stamps, size mismatches, wrong encodings, raw bit flips of serialized
messages) at a bounded rate, while every output topic is watched. Then:

- every process is alive (no crash, no restart was needed);
- every node still answers valid input (estimates of the simulator's images, commands
  answering them, markers answering them, frames);
- no watched output held a non-finite number, and no velocity command exceeded the
  controller's velocity limits;
- each node counted refused messages in its /diagnostics for the subscriptions that
  take reliable input;
- the watchdog fires when the estimator is killed: a zero command within input_timeout
  plus one watchdog period (plus the campaign's scheduling allowance) of the last
  estimate.

The restart figures (killed node back in the loop) are kept as measurements.
"""

from conftest import dds_domain
from trunk_system.fuzz_nodes import run_campaign

PER_TOPIC = 2000
RELIABLE = {'trunk/velocity_command', 'trunk/joint_states', 'trunk/goal_pose',
            'trunk/obstacles'}


def test_fuzz_campaign_leaves_every_node_alive_and_safe(tmp_path, measure):
    domain = int(dds_domain('fuzz')['ROS_DOMAIN_ID'])
    result = run_campaign(str(tmp_path / 'logs'), domain, per_topic=PER_TOPIC, rate=500.0,
                          seed=13, log=print)
    print(result.table())
    measure('watchdog delay (s)', result.watchdog_delay)
    measure('estimator restart to first estimate (s)', result.restart_estimator)
    measure('controller restart to first command (s)', result.restart_controller)
    assert {n: f.crashes for n, f in result.nodes.items()} == dict.fromkeys(result.nodes, 0)
    assert result.answers and all(result.answers.values()), result.answers
    assert all(f.non_finite == 0 and f.out_of_limit == 0 for f in result.nodes.values())
    # the outputs were watched during the campaign, not just after it
    assert result.watched['trunk/velocity_command'] > 100
    assert result.watched['trunk/joint_states_true'] > 100
    assert all(result.sent[s.topic] >= PER_TOPIC for s in result.subscriptions)
    for sub in result.subscriptions:
        refused = result.refused[(sub.node, sub.topic)]
        assert refused is not None, sub
        if sub.topic in RELIABLE:
            assert refused > 0, sub
    assert result.watchdog_delay is not None
    assert 0.0 < result.watchdog_delay <= result.watchdog_bound
    assert all(f.watchdog_failures == 0 for f in result.nodes.values())
    assert result.restart_estimator is not None and result.restart_controller is not None
    assert result.ok, result.problems
