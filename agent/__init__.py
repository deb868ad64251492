"""pe-agent: decentralized pursuit-evasion agents for teams of Pioneer-class robots."""

__version__ = "0.1.0"
