"""Run trunk_system.eval_controller (installed by colcon; `source src/bootstrap.sh` first)."""
from trunk_system.eval_controller import main
raise SystemExit(main())
