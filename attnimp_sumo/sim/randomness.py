"""The sources of randomness through which deleting a vehicle can change traffic it cannot reach, and what
``[sim]`` pins of them (no libsumo here: the batch runner records it without importing SUMO).

docs/DESIGN.md section 5 has the measurements behind each entry.
"""

from __future__ import annotations

from attnimp_sumo.common.config import SimConfig

#: SUMO options of ``[sim] pin_randomness``: each closes a channel through which deleting a vehicle changes
#: vehicles it cannot reach (docs/DESIGN.md section 5, where each was measured).
PIN_OPTIONS = (
    # rerouting devices route on edge weights averaged from the live speeds of every vehicle (every 1 s by
    # default): deleting one vehicle changes the weights of its edges and so the routes (and lanes) every
    # equipped vehicle picks anywhere, at its next periodic reroute or at insertion; 0 = static weights
    "--device.rerouting.adaptation-interval", "0",
    # a random disturbance of the edge weights at each routing call (default 1 = none; pinned against configs)
    "--weights.random-factor", "1",
    # a random delay of every departure, drawn while the route files are read in chunks during the run
    "--random-depart-offset", "0",
)
#: What a session pins, for the records (counterfactual summary.json ``randomness``).
PINNED_SOURCES = {
    "deterministic_drivers": ["driver imperfection sigma = 0 for every vType and every departing vehicle "
                              "(car following)"],
    "pin_randomness": ["rerouting devices: edge weights do not adapt to live speeds "
                       "(--device.rerouting.adaptation-interval 0; routing at insertion and periodic rerouting "
                       "use the net's static travel times)",
                       "edge-weight random factor fixed at 1 (--weights.random-factor 1)",
                       "no random departure offset (--random-depart-offset 0)"],
    "always": ["one random stream per lane (--thread-rngs >= lanes): draws of one lane's vehicles never shift "
               "another lane's", "--threads 1 (a fixed update order)"],
    "placebo_off_route": ["the placebo is on none of the edges still ahead on the routes of the ego and its "
                          "agents (a deletion travels back through a queue one vehicle per step and into the "
                          "strategic lane choice of the vehicles whose route it is on)"],
}


def randomness_record(sim: SimConfig, placebo_off_route: bool = False) -> dict[str, object]:
    """Which channels a session of ``sim`` (and the placebo rule) pins (module constants), for summary.json."""
    pinned = list(PINNED_SOURCES["always"])
    for key, on in (("deterministic_drivers", sim.deterministic_drivers), ("pin_randomness", sim.pin_randomness),
                    ("placebo_off_route", placebo_off_route)):
        if on:
            pinned += PINNED_SOURCES[key]
    return {"deterministic_drivers": sim.deterministic_drivers, "pin_randomness": sim.pin_randomness,
            "placebo_off_route": placebo_off_route, "pinned": pinned,
            "sumo_options": list(PIN_OPTIONS) if sim.pin_randomness else []}
