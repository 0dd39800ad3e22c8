apiVersion: v1
kind: Service
metadata:
  name: mvs2d
  labels:
    app.kubernetes.io/name: mvs2d
spec:
  selector:
    app.kubernetes.io/name: mvs2d
  ports:
    - name: http
      port: 80
      targetPort: http
