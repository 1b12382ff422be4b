"""trailmap: traversability maps and safe waypoints from recorded hiking-trail robot logs.

Implements "Autonomous Hiking Trail Navigation via Semantic Segmentation and Geometric
Analysis" (Reed, Tatsch, Gross, Gu) as an offline pipeline over MCAP / ROS1 / ROS2 logs.
"""

__version__ = "0.1.0"
