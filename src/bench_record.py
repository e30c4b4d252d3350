"""Run trunk_system.bench_record (installed by colcon; `source src/bootstrap.sh` first)."""
from trunk_system.bench_record import main
raise SystemExit(main())
