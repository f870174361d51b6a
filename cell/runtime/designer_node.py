"""The designer node: rpc/design with a learned policy, the design search, or the scripted designer."""
from __future__ import annotations

from cell.core.messages import Instruction, LogMsg, SceneMsg
from cell.runtime.rpc import RPC_DESIGN, instruction_of


class DesignerService:
    """Serves rpc/design with a learned policy (`policy` folder) or the scripted baseline."""

    def __init__(self, bus, policy: str | None = None, scripted: bool = False, search_k: int = 1,
                 search_budget: float = 30.0, seed: int = 0, feasible=None, scripted_anchor=False, refine: int = 0):
        from cell.designer.designer import Designer
        self.bus = bus
        self.scripted = scripted
        self.designer = None if scripted else Designer(policy)
        self.search = None
        if not scripted and (search_k > 1 or refine):
            from cell.designer.search import Search
            self.search = Search(self.designer.model, k=search_k, budget_s=search_budget, seed=seed,
                                 feasible=feasible, scripted=scripted_anchor, refine=refine)
        self._loop = None
        bus.serve(RPC_DESIGN, self.design)
        bus.declare_alive("designer")

    def close(self):
        if self.search is not None:
            self.search.close()

    def _log(self, level: str, text: str):
        self.bus.publish("log", LogMsg(level=level, text=text, source="designer"))

    def _cover(self, scene, step: int, refused_ids) -> Instruction:
        """A spare block across the hole near a ray; with none long enough, the deck after the
        hole laid again where its holes clear the rays by more (the scripted layout's, when the
        bridge is that layout); neither: the no-op (the verdict stands as scanned)."""
        import copy

        from cell.designer.scripted import cover_for
        from cell.runtime.controller import COVER_MARGIN
        refused = {i for i, b in enumerate(scene.blocks) if b.id in refused_ids}
        p = cover_for(scene, scene.meta["cover"][0], refused)
        if p is not None:
            return instruction_of(p, scene, step, "cover")
        loop = self._loop if self.scripted else getattr(self.search, "_loop", None)
        if loop is not None:
            p, note = copy.deepcopy(loop).relay_near_ray(scene, COVER_MARGIN)
            if p is not None and p.index not in refused:
                self._log("info", f"re-design at step {step}: {note}")
                return instruction_of(p, scene, step, "re-lay")
        return instruction_of(None, scene, step, "cover", final=True)

    def design(self, msg: SceneMsg) -> Instruction:
        scene = msg.to_scene()
        if msg.source == "perception":      # refuse to design from a scene we are unsure of
            from cell.perception import check_confidence
            check_confidence(scene)
        step = int(scene.meta.get("step", 0))
        refused_ids = set(scene.meta.get("refused", ()))
        if scene.meta.get("cover"):       # a standing bridge with a hole near a ray: a spare over it
            return self._cover(scene, step, refused_ids)
        if self.scripted:
            from cell.designer.scripted import ClosedLoop
            if step == 0 or self._loop is None:
                self._loop = ClosedLoop(scene)
            p, note = self._loop.next(scene)
            if note:   # the recording marks every step that departs from the step-0 plan
                level = "warning" if p is None else "info"
                self._log(level, f"re-design at step {step}: {note}")
            # The scripted designer's no-op is its last word (all placed, or it gave up): the
            # scene will not change by itself, so asking again until the step limit is idle time.
            return instruction_of(p, scene, step, "scripted", final=p is None)
        # the controller lists the blocks whose moves were refused since the scene last changed
        refused = {i for i, b in enumerate(scene.blocks) if b.id in refused_ids}
        # a continued build: the blocks already in place stay where they are
        placed_ids = set(scene.meta.get("placed", ()))
        placed = {i for i, b in enumerate(scene.blocks) if b.id in placed_ids}
        if self.search is not None:
            from cell.designer.search import as_placement
            a, info = self.search.step(scene, step, refused=refused, fixed=placed)
            if step and info.get("replanned"):
                self._log("info", f"re-design at step {step}: the scene is not the one predicted, "
                                  f"searched afresh ({info.get('sims', 0)} simulations)")
            tag = f"search-k{self.search.k}" + ("+scripted" if self.search.scripted else "")
            return instruction_of(as_placement(a), scene, step, f"{tag} ({info.get('source')})")
        return instruction_of(self.designer.propose(scene, refused | placed), scene, step, "policy")
