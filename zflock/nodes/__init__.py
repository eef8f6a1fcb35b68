"""The node programs that need nothing but the core (recorder, router), and the skeleton all nodes share."""
