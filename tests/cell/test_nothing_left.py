"""A build ends when its designer has nothing left to place: the first no-op on a bridge that
does not stand ends it (the scene will not change by itself, nor the answer), not the horizon."""
from cell.core.scene import make_scene
from cell.runtime.build import BuildOptions, run_build
from cell.runtime.bus import Bus
from cell.runtime.rpc import RPC_DESIGN, instruction_of


def test_the_designers_no_op_ends_the_build_there():
    a, b = Bus.pair()
    asked = []

    def no_op(msg):
        scene = msg.to_scene()
        asked.append(int(scene.meta.get("step", 0)))
        return instruction_of(None, scene, asked[-1], "test: nothing to place")
    try:
        b.serve(RPC_DESIGN, no_op)
        b.declare_alive("designer")
        r = run_build(make_scene([0.2, 0.2, 0.2], gap=0.3),
                      BuildOptions(policy="", designer="scripted", scan="ground_truth", low_level="teleport",
                                   serve_local=("planner", "twin"),
                                   record=False, display=None), bus=a)
    finally:
        b.close()
    assert not r.verified and r.report.fault is None and r.report.nothing_left
    assert asked == [0] and r.report.moves == 0
    assert "the designer has nothing left to place" in r.summary()
