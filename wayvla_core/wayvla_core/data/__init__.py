"""Demonstration data: episodes from bags (`episode`), planner windows and expert segments (`windows`), and the
torch dataset with its on-disk cache (`dataset`, imported on demand because it needs torch and cv2)."""
