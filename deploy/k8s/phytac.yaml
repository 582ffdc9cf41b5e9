# phytac-server on Kubernetes: a Deployment of two or more replicas that
# share a resume key (a session continues on any replica from its token),
# with a Service, a PodDisruptionBudget, a HorizontalPodAutoscaler and a
# NetworkPolicy. One bidirectional ServoStep stream per grasp keeps a
# session on one pod while it streams; a plain Service balances per
# connection, so a controller should open one channel per gripper.
#
# Before applying: create the resume key Secret, the same for all
# replicas:
#   kubectl create secret generic phytac-resume-key \
#     --from-file=resume.key=<(head -c 32 /dev/urandom)
apiVersion: apps/v1
kind: Deployment
metadata:
  name: phytac-server
  labels:
    app.kubernetes.io/name: phytac-server
    app.kubernetes.io/version: "0.1.0"
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: phytac-server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: phytac-server
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      # Longer than preStop (5 s) plus PHYTAC_SHUTDOWN_GRACE_S (10 s), so
      # streams drain before SIGKILL.
      terminationGracePeriodSeconds: 25
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: phytac-server
        - maxSkew: 1
          topologyKey: topology.kubernetes.io/zone
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: phytac-server
      containers:
        - name: phytac-server
          image: phytac-server:0.1.0
          imagePullPolicy: IfNotPresent
          args: []
          env:
            - name: PHYTAC_LISTEN
              value: "0.0.0.0:50051"
            - name: PHYTAC_METRICS_LISTEN
              value: "0.0.0.0:9464"
            - name: PHYTAC_RESUME_KEY_FILE
              value: /var/run/phytac/resume.key
            - name: PHYTAC_SHUTDOWN_GRACE_S
              value: "10"
            - name: PHYTAC_KEEPALIVE_INTERVAL_S
              value: "10"
            - name: PHYTAC_KEEPALIVE_TIMEOUT_S
              value: "5"
            - name: PHYTAC_MAX_CONCURRENT_CALLS
              value: "256"
            - name: PHYTAC_LOG
              value: "info"
            - name: PHYTAC_LOG_FORMAT
              value: "json"
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9464
              protocol: TCP
          volumeMounts:
            - name: resume-key
              mountPath: /var/run/phytac
              readOnly: true
          # The health Check answers in well under 10 ms; the timeouts
          # leave room for a pod whose two cores run goal batches.
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 2
            timeoutSeconds: 5
            failureThreshold: 30
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            timeoutSeconds: 5
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          lifecycle:
            # Leave the Service's endpoints before SIGTERM starts the drain.
            preStop:
              exec:
                command: ["/bin/sleep", "5"]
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
            privileged: false
            capabilities:
              drop: ["ALL"]
            seccompProfile:
              type: RuntimeDefault
      volumes:
        - name: resume-key
          secret:
            secretName: phytac-resume-key
            defaultMode: 0400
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
    - name: metrics
      port: 9464
      targetPort: metrics
      protocol: TCP
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: phytac-server
  labels:
    app.kubernetes.io/name: phytac-server
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: phytac-server
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: phytac-server
  labels:
    app.kubernetes.io/name: phytac-server
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: phytac-server
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    # Sessions resume from their tokens on any replica, but a scale-down
    # still ends streams: shrink slowly.
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: phytac-server
  labels:
    app.kubernetes.io/name: phytac-server
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: phytac-server
  policyTypes: ["Ingress", "Egress"]
  ingress:
    # gRPC from the robot controllers' pods (label them so).
    - from:
        - podSelector:
            matchLabels:
              phytac.io/client: "true"
      ports:
        - port: 50051
          protocol: TCP
    # gRPC health from the kubelet is not subject to NetworkPolicy; metrics
    # from the monitoring namespace.
    - from:
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: monitoring
      ports:
        - port: 9464
          protocol: TCP
  # The server calls nothing.
  egress: []
