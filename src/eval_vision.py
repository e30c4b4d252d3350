"""Run trunk_system.eval_vision (installed by colcon; `source src/bootstrap.sh` first)."""
from trunk_system.eval_vision import main
raise SystemExit(main())
