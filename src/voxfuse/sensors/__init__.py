"""Sensor models: depth noise, IMU noise, IMU integration."""
