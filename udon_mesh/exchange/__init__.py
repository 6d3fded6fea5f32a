"""The peer protocol, once for both drivers: per peer what it holds (acks), what it is owed, the byte budget."""

from udon_mesh.exchange.bounds import Bounds, BoundsConfig
from udon_mesh.exchange.budget import Weights
from udon_mesh.exchange.initial import initial_map
from udon_mesh.exchange.member import Arrival, TeamMember
from udon_mesh.exchange.protocol import CONTROL, MAP, Incoming, Outgoing, PeerProtocol, PeerStats

__all__ = [
    "CONTROL",
    "MAP",
    "Arrival",
    "Bounds",
    "BoundsConfig",
    "Incoming",
    "Outgoing",
    "PeerProtocol",
    "PeerStats",
    "TeamMember",
    "Weights",
    "initial_map",
]
