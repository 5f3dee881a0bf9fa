from tactedge.cli import main

raise SystemExit(main())
