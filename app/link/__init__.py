"""The robot link: wire protocol, link statistics, sockets."""
