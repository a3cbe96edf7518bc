//! Inter-process messages and iceoryx2 services.
