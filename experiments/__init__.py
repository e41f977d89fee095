"""The report's comparisons over seeds, and recipe screening: experiment machinery on top of
the teacher's training (it reads teacher; teacher never reads it).

Public API:
  load_table(path, ...) -> Table                  the cells file (experiments/cells.toml)
  Layout.under(root)                              where the table's runs, shipped runs, docs live
  run_table(table, layout, ...) -> [RunState]     train, evaluate and ship what is missing
  status_text(table, layout) -> str               what is done, what is left
  write_report(table, layout) -> [Path]           docs/EXPERIMENTS.md, experiments.json, .png
  pack(table, layout, dir) / unpack(parts, layout)  the table's state between machines
  load_screen(path) -> Screen                     a screen file (experiments/teacher_v3_screen.toml)
"""

from pentapede.lazy_names import module_getattr

_LAZY = {  # name: its module, loaded on first use (PEP 562): a script's refusals skip JAX
    "ExperimentError": "experiments.cells",
    "Table": "experiments.cells",
    "load_table": "experiments.cells",
    "Layout": "experiments.run_states",
    "RunState": "experiments.run_states",
    "status_text": "experiments.run_states",
    "run_table": "experiments.runner",
    "write_report": "experiments.report",
    "check_pack_parts": "experiments.packing",
    "pack": "experiments.packing",
    "unpack": "experiments.packing",
    "Screen": "experiments.screening",
    "ScreenError": "experiments.screening",
    "load_screen": "experiments.screening",
}
__all__ = sorted(_LAZY)

__getattr__ = module_getattr(__name__, _LAZY)
