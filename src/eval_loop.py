"""Run trunk_system.eval_loop (installed by colcon; `source src/bootstrap.sh` first)."""
from trunk_system.eval_loop import main
raise SystemExit(main())
