# phytac-server on Kubernetes. One bidirectional ServoStep stream per grasp
# keeps a session on one pod by construction; a plain Service balances per
# connection, so controllers should open one channel per gripper.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: phytac-server
  labels:
    app.kubernetes.io/name: phytac-server
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: phytac-server
  template:
    metadata:
      labels:
        app.kubernetes.io/name: phytac-server
    spec:
      # Longer than PHYTAC_SHUTDOWN_GRACE_S, so streams drain before SIGKILL.
      terminationGracePeriodSeconds: 20
      containers:
        - name: phytac-server
          image: phytac-server:latest
          imagePullPolicy: IfNotPresent
          args: []
          env:
            - name: PHYTAC_LISTEN
              value: "0.0.0.0:50051"
            - name: PHYTAC_SHUTDOWN_GRACE_S
              value: "10"
            - name: PHYTAC_MAX_CONCURRENT_CALLS
              value: "256"
            - name: PHYTAC_LOG
              value: "info"
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
          livenessProbe:
            grpc:
              port: 50051
            initialDelaySeconds: 5
            periodSeconds: 10
          resources:
            requests:
              cpu: "2"
              memory: 512Mi
            limits:
              memory: 2Gi
          securityContext:
            runAsNonRoot: true
            runAsUser: 10001
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
---
apiVersion: v1
kind: Service
metadata:
  name: phytac-server
  labels:
    app.kubernetes.io/name: phytac-server
spec:
  selector:
    app.kubernetes.io/name: phytac-server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
