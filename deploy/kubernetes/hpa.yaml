apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: mvs2d
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: mvs2d
  minReplicas: 2
  maxReplicas: 20
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
