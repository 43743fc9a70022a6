"""The simulator's command-source claim (muscle_naf.command_claim): pure logic, no ROS."""
import pytest

from muscle_naf.command_claim import CommandClaim


def test_first_source_claims_and_others_are_refused_while_it_is_active():
    c = CommandClaim(timeout=2.0)
    assert c.admit('agent#1', 0.0)
    assert not c.admit('rogue', 0.5)
    assert c.admit('agent#1', 1.0)
    assert not c.admit('rogue', 2.9)          # 1.9 s after the claimant's last command
    assert c.owner == 'agent#1' and c.handovers == 1


def test_claim_passes_on_after_the_claimant_is_silent_for_the_timeout():
    c = CommandClaim(timeout=2.0)
    assert c.admit('agent#1', 0.0)
    assert c.admit('agent#2', 2.01)            # a restarted controller takes over
    assert not c.admit('agent#1', 2.5)         # and the old one is now refused
    assert c.owner == 'agent#2' and c.handovers == 2


def test_refused_commands_do_not_extend_or_steal_the_claim():
    c = CommandClaim(timeout=1.0)
    c.admit('a', 0.0)
    for t in (0.2, 0.4, 0.6, 0.8, 1.0):
        assert not c.admit('b', t)
    assert c.admit('b', 1.01)                  # a's last accepted command was at 0.0


@pytest.mark.parametrize('bad', [0.0, -1.0, float('nan'), float('inf')])
def test_bad_timeout_is_a_clear_error(bad):
    with pytest.raises(ValueError, match='claim timeout'):
        CommandClaim(bad)
