from pgsim.orchestrator.cli import main

main()
