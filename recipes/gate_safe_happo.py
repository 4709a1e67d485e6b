"""Train the paper's method on the gate (placeholder until the recipe lands)."""
import sys

print("gate_safe_happo: sequential HAPPO + per-agent Lagrangian + EI budget allocation "
      "on the gate scene. Not implemented yet.")
sys.exit(1)
