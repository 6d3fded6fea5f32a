"""The Zenoh agent daemon (``udon-agent``): one robot's long-running mapper driving a consensus agent."""
