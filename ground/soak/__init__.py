"""`cmpc soak` and the faults it injects: ``run`` flies the stack for hours under a seeded schedule
of faults and writes what happened; ``faults`` holds the relays and loads it injects them with
(UDP and TCP relays that drop, delay, reorder or stall; a busy CPU; a MAVLink flood)."""
