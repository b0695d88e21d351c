"""The reference agents of offirl-bench and the building blocks they share."""
