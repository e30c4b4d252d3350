"""Run trunk_system.fuzz_nodes (installed by colcon; `source src/bootstrap.sh` first)."""
from trunk_system.fuzz_nodes import main
raise SystemExit(main())
