"""Route modelling on road networks (Ziebart et al. 2008's taxi-driver experiment).

States are directed road segments, actions the moves to successor segments. See docs/routing.md.
The figures of the route experiment are in the submodule ``maxent_jax.routing.plot`` (matplotlib,
the ``plot`` extra, imported when a figure is drawn).
"""

from maxent_jax.routing.baselines import (
    action_best_routes,
    action_route_log_probs,
    fit_action,
    fit_mmp,
    linear_costs,
    time_costs,
)
from maxent_jax.routing.city import city_for_size, make_city
from maxent_jax.routing import plot
from maxent_jax.routing.destination import (
    candidate_log_partitions,
    destination_accuracy,
    destination_posterior,
)
from maxent_jax.routing.drivers import (
    TRUE_COSTS_SECONDS,
    Drivers,
    MatchedTrips,
    Trips,
    load_trips,
    make_trips,
    popular_destinations,
    save_trips,
    simulate_drivers,
    simulate_trips,
    trips_from_matched,
    validate_trips,
)
from maxent_jax.routing.features import (
    RouteFeatures,
    costs_in_seconds,
    route_features,
    seconds_standard_errors,
)
from maxent_jax.routing.maxent import (
    MaxEntRoutes,
    best_routes,
    choose_horizon,
    fit_maxent,
    make_batch,
    maxent_covariance,
    maxent_log_probs,
    route_mdp,
)
from maxent_jax.routing.metrics import route_match, route_matches, summarize
from maxent_jax.routing.network import RoadNetwork, from_records, load_helsinki, load_sumo

__all__ = [
    "TRUE_COSTS_SECONDS",
    "Drivers",
    "MatchedTrips",
    "MaxEntRoutes",
    "RoadNetwork",
    "RouteFeatures",
    "Trips",
    "action_best_routes",
    "action_route_log_probs",
    "best_routes",
    "candidate_log_partitions",
    "choose_horizon",
    "city_for_size",
    "costs_in_seconds",
    "destination_accuracy",
    "destination_posterior",
    "fit_action",
    "fit_maxent",
    "fit_mmp",
    "from_records",
    "linear_costs",
    "load_helsinki",
    "load_sumo",
    "load_trips",
    "make_batch",
    "make_city",
    "make_trips",
    "maxent_covariance",
    "maxent_log_probs",
    "plot",
    "popular_destinations",
    "route_features",
    "route_match",
    "route_matches",
    "route_mdp",
    "save_trips",
    "seconds_standard_errors",
    "simulate_drivers",
    "simulate_trips",
    "summarize",
    "time_costs",
    "trips_from_matched",
    "validate_trips",
]
